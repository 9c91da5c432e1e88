"""Two sweep trials at once on one machine: how many torch threads each stage process should get.

    python benchmarks/sweep_workers.py [--data DIR --tasks reach] [--seconds 20] [--rounds 2]

Each arrangement runs the CPU GC-MAE preset's optimiser step (``train.BareStep``, bf16 where the CPU
has bf16 instructions, as the preset trains) in separate processes that start stepping together and
stop after ``--seconds``; its ``samples_per_s`` is the sum over the processes:

- ``one``: one process at torch's default threads (every core): ``lift3dvla sweep`` with one worker;
- ``shared``: two processes, each with half the cores: ``--workers 2`` now (``stage_threads``);
- ``oversubscribed``: two processes, each with every core: ``--workers 2`` before, every parallel op
  waiting on a thread the other process holds descheduled.

The arrangements take turns, ``--rounds`` times (so a load change hits each alike); the medians are
reported with ``shared_speedup`` and ``oversubscribed_speedup``, each against ``one`` from the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))
from common import report  # noqa: E402


def child(threads: int, seconds: float, ready: str, parties: int, data: str, tasks: str) -> None:
    """Step one model from the moment every party is ready for ``seconds``; print its samples/s."""
    import torch

    torch.set_num_threads(threads)
    from train import BareStep, build_datamodule

    from lift3dvla.training.precision import cpu_bf16_support

    datamodule = build_datamodule("gcmae", data, tasks, 32, 0)
    datamodule.setup("fit")
    torch.manual_seed(0)
    step = BareStep("gcmae", datamodule, "bf16" if cpu_bf16_support().native else "fp32")
    for _ in range(2):  # warm-up: allocations, oneDNN kernels
        step()
    open(os.path.join(ready, str(os.getpid())), "w").close()
    while len(os.listdir(ready)) < parties:
        time.sleep(0.01)
    start, samples = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        samples += step()
    print(json.dumps({"samples_per_s": samples / (time.perf_counter() - start)}))


def arrangement(threads: list[int], seconds: float, data: str, tasks: str) -> float:
    """Summed samples/s of one process per entry of ``threads`` (its torch threads), run together."""
    with tempfile.TemporaryDirectory() as ready:
        procs = [subprocess.Popen([sys.executable, __file__, "--child", str(n), "--seconds", str(seconds), "--ready", ready,
                                   "--parties", str(len(threads)), "--data", data, "--tasks", tasks],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "OMP_NUM_THREADS": str(n)},
                                  text=True)
                 for n in threads]
        outs = [proc.communicate() for proc in procs]
    for proc, (_, err) in zip(procs, outs):
        if proc.returncode:
            raise SystemExit(f"a child process failed:\n{err[-3000:]}")
    return sum(json.loads(out.strip().splitlines()[-1])["samples_per_s"] for out, _ in outs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", help="directory of collected stores (default: collect a small one)")
    parser.add_argument("--tasks", default="reach")
    parser.add_argument("--seconds", type=float, default=20.0, help="each arrangement's stepping time")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--ready", help=argparse.SUPPRESS)
    parser.add_argument("--parties", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.seconds, args.ready, args.parties, args.data, args.tasks)
        return
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from lift3dvla.sweeps.runner import stage_threads, usable_cores

    cores = usable_cores()
    arrangements = {"one": [cores], "shared": [stage_threads(2, cores)] * 2, "oversubscribed": [cores] * 2}
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            from train import collect_store

            data = os.path.join(tmp, "data")
            collect_store(data, args.tasks)
        rates: dict[str, list[float]] = {name: [] for name in arrangements}
        for round_ in range(args.rounds):
            for name, threads in (reversed(arrangements.items()) if round_ % 2 else arrangements.items()):
                rates[name].append(arrangement(threads, args.seconds, data, args.tasks))
                print(f"round {round_}: {name} {threads} threads: {rates[name][-1]:.1f} samples/s", flush=True)
    median = {name: statistics.median(r) for name, r in rates.items()}
    report({"cores": cores, "seconds": args.seconds, "rounds": args.rounds,
            **{f"{name}_samples_per_s": value for name, value in median.items()},
            "shared_speedup": median["shared"] / median["one"],
            "oversubscribed_speedup": median["oversubscribed"] / median["one"]})


if __name__ == "__main__":
    main()
