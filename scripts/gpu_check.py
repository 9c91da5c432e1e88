"""One stage of ``scripts/gpu_check.sh``: a paper preset for a few steps, with its samples/s and peak
GPU memory; and the script's closing summary.

    python scripts/gpu_check.py stage configs/gcmae/paper.yaml --out DIR [--weights PATH]
        [--accelerator gpu|cpu] [--steps 5] [--batch N] [--devices 1] -- [fit overrides: --data.init_args.data_dir ...]
    python scripts/gpu_check.py summary DIR

A stage reads the preset, then its smoke file (``configs/smoke/tiny-*.yaml``: the toy model, one
validation batch, one rollout of 5 steps), then a file written here from the preset itself with what
the check keeps of it: on a GPU its accelerator, its strategy (vla-paper's FSDP) and its loader workers;
with ``--weights`` its whole model section, the local weights at the preset's own ``pretrained_path``
(the encoder's for GC-MAE, the LLM's for the VLA). The smoke files never set the precision, so
bf16-mixed is always the preset's. ``samples_per_s``: the ``Throughput`` callback (the preset's own, or
one added) over every training batch after the first, the GPU waited for at each batch end;
``peak_gpu_mem_gib``: ``torch.cuda.max_memory_allocated`` over the whole fit (validation and the
rollout included). Each stage prints one JSON line last and writes it to ``DIR/<stage>.json``; the
summary prints one line per stage and then all of them as one JSON line.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
import warnings
from pathlib import Path

import torch
import yaml

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))  # their one-line JSON report
from common import report  # noqa: E402

from lift3dvla.callbacks import Throughput  # noqa: E402
from lift3dvla.sweeps.smoke import SMOKE_CONFIGS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VERSION = "gpu-check"  # each stage logs to DIR/runs/<stage>/gpu-check, so the next stage finds encoder.pt
STAGES = ("gcmae", "mlp", "vla")  # the smoke files' logger names, in the order the script runs them


class RunThroughput(Throughput):
    """``Throughput`` over all of a short run: one window of every batch after the first, each batch's
    GPU work finished before the clock is read (CUDA runs asynchronously)."""

    def on_train_start(self, trainer, pl_module) -> None:
        self.window = max(1, int(min(trainer.num_training_batches, trainer.max_steps)) - 1)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        if pl_module.device.type == "cuda":
            torch.cuda.synchronize(pl_module.device)
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)


def _set_pretrained_path(section: dict, path: str) -> bool:
    """Set ``pretrained_path`` where a model section names it (its own init_args, a group of them such as
    the VLA's ``llm``, or a nested class's)."""
    init_args = (section.get("init_args") or {}) if "class_path" in section else section
    if "pretrained_path" in init_args:
        init_args["pretrained_path"] = path
        return True
    return any(_set_pretrained_path(value, path) for value in init_args.values() if isinstance(value, dict))


def kept_settings(preset: dict, preset_name: str, accelerator: str, devices: int, weights: str | None) -> dict:
    """The config read after the smoke file: what the check keeps of the preset (see the module's text)."""
    kept: dict = {}
    if accelerator == "gpu":
        trainer = preset["trainer"]
        kept["trainer"] = {"accelerator": "gpu", "devices": devices, "strategy": trainer.get("strategy", "auto")}
        kept["data"] = {"init_args": {"num_workers": preset["data"]["init_args"].get("num_workers", 0)}}
    if weights:
        model = copy.deepcopy(preset["model"])
        if not _set_pretrained_path(model, weights):
            raise SystemExit(f"gpu_check: --weights {weights}: {preset_name} names no pretrained_path to load it into")
        kept["model"] = model
    return kept


def fit_args(preset: Path, smoke: Path, kept: Path | None, out: Path, steps: int, batch: int | None) -> list[str]:
    """``lift3dvla fit``'s arguments for the stage, before the caller's own overrides."""
    configs = [str(preset), str(smoke), *([str(kept)] if kept else [])]
    return [
        *(arg for config in configs for arg in ("-c", config)),
        # up to `steps` batches of one epoch, validation (one batch) and the rollout at its end
        "--trainer.max_steps", str(steps), "--trainer.limit_train_batches", str(steps), "--trainer.val_check_interval", "1.0",
        "--trainer.logger.init_args.save_dir", str(out / "runs"), "--trainer.logger.init_args.version", VERSION,
        *(["--data.init_args.batch_size", str(batch)] if batch else []),
    ]


def use_run_throughput(callbacks: list) -> RunThroughput:
    """Put a ``RunThroughput`` where the preset's ``Throughput`` is (same batch key), or last."""
    existing = [i for i, c in enumerate(callbacks) if isinstance(c, Throughput)]
    timer = RunThroughput(batch_key=callbacks[existing[0]].batch_key) if existing else RunThroughput()
    for i in reversed(existing):
        del callbacks[i]
    callbacks.insert(existing[0] if existing else len(callbacks), timer)
    return timer


def run_stage(args: argparse.Namespace) -> None:
    from lift3dvla.parsing.lightning import run_lightning_cli

    if args.accelerator == "gpu" and not torch.cuda.is_available():
        raise SystemExit("gpu_check: --accelerator gpu: no CUDA device here; --cpu (GPU_CHECK_ACCELERATOR=cpu) "
                         "runs the same stages on the CPU")
    if args.weights and not Path(args.weights).exists():
        raise SystemExit(f"gpu_check: --weights {args.weights}: no such file or directory")
    preset_path = ROOT / args.preset
    preset = yaml.safe_load(preset_path.read_text())
    smoke = ROOT / SMOKE_CONFIGS[preset["model"]["class_path"]]
    stage = yaml.safe_load(smoke.read_text())["trainer"]["logger"]["init_args"]["name"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    kept = kept_settings(preset, args.preset, args.accelerator, args.devices, args.weights)
    kept_path = out / f"{stage}-kept.yaml" if kept else None
    if kept_path:
        kept_path.write_text(yaml.safe_dump(kept, sort_keys=False))
    batch = args.batch or (16 if args.accelerator == "gpu" else None)
    # LightningCLI warns that sys.argv (this script's) is there beside args; a launcher of several GPUs reruns it
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
    cli = run_lightning_cli([*fit_args(preset_path, smoke, kept_path, out, args.steps, batch), *args.fit_args], run=False)
    trainer = cli.trainer
    use_run_throughput(trainer.callbacks)
    cuda = trainer.strategy.root_device.type == "cuda"
    if cuda:
        torch.cuda.reset_peak_memory_stats(trainer.strategy.root_device)
    start = time.perf_counter()
    trainer.fit(cli.model, datamodule=cli.datamodule)
    seconds = time.perf_counter() - start
    if not trainer.is_global_zero:
        return
    rate = trainer.callback_metrics.get("train/samples_per_s")
    result = {
        "stage": stage, "preset": args.preset, "weights": args.weights, "accelerator": trainer.strategy.root_device.type,
        "device": torch.cuda.get_device_name(trainer.strategy.root_device) if cuda else "cpu",
        "devices": trainer.world_size, "strategy": type(trainer.strategy).__name__, "precision": trainer.precision,
        "steps": trainer.global_step, "batch_size": cli.datamodule.batch_size,
        "samples_per_s": None if rate is None else float(rate),
        "peak_gpu_mem_gib": torch.cuda.max_memory_allocated(trainer.strategy.root_device) / 2**30 if cuda else None,
        "fit_s": seconds, "log_dir": trainer.log_dir,
    }
    (out / f"{stage}.json").write_text(json.dumps(result))
    report(result)


def summary(args: argparse.Namespace) -> None:
    """One line per stage, then every stage's numbers as one JSON line."""
    out = Path(args.out)
    missing = [stage for stage in STAGES if not (out / f"{stage}.json").is_file()]
    if missing:
        raise SystemExit(f"gpu_check: {out}: no result of stage {', '.join(missing)}")
    stages = {stage: json.loads((out / f"{stage}.json").read_text()) for stage in STAGES}
    for stage, r in stages.items():
        memory = "-" if r["peak_gpu_mem_gib"] is None else f"{r['peak_gpu_mem_gib']:.2f} GiB"
        rate = "-" if r["samples_per_s"] is None else f"{r['samples_per_s']:.1f}"
        print(f"{stage:5} {r['preset']}, {r['strategy']}, {r['precision']}, {r['weights'] or 'tiny model'}: batch "
              f"{r['batch_size']}, {r['steps']} steps, {rate} samples/s, peak GPU memory {memory}")
    report({"device": stages["gcmae"]["device"],
            **{f"{s}_{key}": r[key] for s, r in stages.items() for key in ("samples_per_s", "peak_gpu_mem_gib", "steps")},
            "ok": all(r["samples_per_s"] is not None for r in stages.values())})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    stage = commands.add_parser("stage", help="one preset for a few steps")
    stage.add_argument("preset", help="a preset under configs/, e.g. configs/gcmae/paper.yaml")
    stage.add_argument("--out", required=True, help="work directory: logs under runs/, the result as <stage>.json")
    stage.add_argument("--weights", help="local weights for the preset's pretrained_path (default: the smoke file's tiny model)")
    stage.add_argument("--accelerator", choices=["gpu", "cpu"], default="gpu")
    stage.add_argument("--steps", type=int, default=5, help="training batches (samples/s is timed over all but the first)")
    stage.add_argument("--batch", type=int, help="per-device batch (default: 16 on a GPU, the policy presets' own; "
                                                  "the smoke file's 2 on a CPU)")
    stage.add_argument("--devices", type=int, default=1, help="GPUs (default 1)")
    done = commands.add_parser("summary", help="the stages' results, one JSON line last")
    done.add_argument("out")
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)  # after --: more lift3dvla fit overrides
    args = parser.parse_args(argv[:split])
    args.fit_args = argv[split + 1:]
    if args.command == "stage" and args.steps < 2:
        parser.error(f"--steps must be >= 2 (the first batch is not timed), got {args.steps}")
    if args.command == "stage":
        run_stage(args)
    else:
        summary(args)


if __name__ == "__main__":
    main()
