"""``lift3dvla eval``: roll a policy checkpoint out in MetaWorld and write the results as JSON.

    lift3dvla eval --ckpt PATH --tasks button-press,reach --episodes 25 --seeds 0,1,2 --workers 2
                   --out eval.json [--video-dir DIR] [--max-steps 200]

eval.json: ``per_episode`` (task, seed, success, first_success_step, episode_return, steps, error),
``per_task`` (success rate per evaluation seed, mean and std over seeds), ``overall`` (mean over
tasks), and the checkpoint, its policy's config and the package versions.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from lift3dvla.parsing import build_eval_parser


def main(argv: list[str]) -> int:
    parser = build_eval_parser()
    args = parser.parse_args(argv)
    fail = parser.error
    if args.episodes < 1:
        fail(f"--episodes must be >= 1, got {args.episodes}")
    if args.workers < 0:
        fail(f"--workers must be >= 0, got {args.workers}")
    if args.max_steps < 1:
        fail(f"--max-steps must be >= 1, got {args.max_steps}")
    out = Path(args.out)
    if out.exists() and out.is_dir():
        fail(f"--out {out} is a directory; give a file path such as {out / 'eval.json'}")
    for flag, folder in (("--out", out.parent), ("--video-dir", Path(args.video_dir) if args.video_dir else None)):
        if folder is None:
            continue
        try:  # the results must have somewhere to go before hours of rollouts
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            fail(f"{flag}: folder {folder} cannot be created ({error.strerror or type(error).__name__})")
        if not os.access(folder, os.W_OK):
            fail(f"{flag}: folder {folder} is not writable")

    # Checks that need the checkpoint happen here, before any rollout starts.
    import lift3dvla.envs  # noqa: F401  (rendering set-up before MuJoCo)
    from lift3dvla.data.collect import package_versions
    from lift3dvla.envs import ACTION_DIM, STATE_DIM, resolve_tasks
    from lift3dvla.evaluation import evaluate, load_policy, summarize

    try:
        policy = load_policy(args.ckpt)
        tasks = resolve_tasks(args.tasks) if args.tasks else list(policy.trained_tasks)
    except (ValueError, FileNotFoundError) as error:
        fail(str(error))
    if not tasks:
        fail("--tasks is needed: the checkpoint does not record its training tasks")
    trained = list(policy.trained_tasks)
    untrained = [t for t in tasks if trained and t not in trained]
    if untrained and not args.allow_untrained_tasks:
        fail(f"--tasks: {', '.join(untrained)} not among the policy's training tasks ({', '.join(trained)}); "
             "pass --allow-untrained-tasks to roll them out anyway")
    dims = (policy.state_dim, policy.action_dim)
    if dims != (STATE_DIM, ACTION_DIM):
        fail(f"{args.ckpt} has state_dim={dims[0]}, action_dim={dims[1]}; MetaWorld needs {STATE_DIM} and {ACTION_DIM}")
    config = {"policy": type(policy).__name__, **policy.config, "encoder": type(policy.encoder).__name__,
              "encoder_config": policy.encoder.config}
    del policy

    start = time.time()
    results = evaluate(args.ckpt, tasks, args.seeds, args.episodes, args.workers, args.max_steps,
                       record_first=args.video_dir is not None, progress=not args.no_progress)
    summary = summarize(results, args.seeds, args.episodes)
    if args.video_dir:
        from lift3dvla.evaluation.video import write_gif

        for result in results:
            if result.frames:
                write_gif(Path(args.video_dir) / f"{result.task}-seed{result.seed}.gif", result.frames)
    report = {
        "checkpoint": str(Path(args.ckpt).resolve()),
        "tasks": tasks,
        "seeds": args.seeds,
        "episodes_per_seed": args.episodes,
        "max_steps": args.max_steps,
        "seconds": round(time.time() - start, 1),
        "per_episode": [r.to_json() for r in results],
        **summary,
        "config": json.loads(json.dumps(config, default=str)),
        "versions": package_versions(),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(out)
    for task, row in summary["per_task"].items():
        low, high = row["wilson_95"]
        print(f"  {task:<28} {row['successes']}/{row['episodes']} rollouts succeeded: {row['successes'] / row['episodes']:.0%} "
              f"[{low:.0%}, {high:.0%}] (Wilson 95%); per seed {row['success_rate']:.3f} +- {row['std']:.3f} over {len(args.seeds)} seed(s)")
    overall = summary["overall"]
    print(f"overall success {overall['success_rate']:.3f} (the mean over {overall['tasks']} task(s) of {overall['episodes']} rollouts); wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
