"""Success rates of the expert and of blind controllers, and demonstration recording.

    python -m data_pipelines.envs --task lift --controller expert --episodes 100
    python -m data_pipelines.envs --task lift --controller fixed-grip --grips 0.5,1,1.8,3
    python -m data_pipelines.envs --task align --record 50 --out demos/align.npz
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from data_pipelines.envs import baselines, demos, rollout, tasks


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m data_pipelines.envs", description=__doc__.split("\n\n")[0])
  parser.add_argument("--task", required=True, choices=tasks.TASKS, help="which task")
  parser.add_argument("--controller", default="expert", choices=("expert", "mean-expert", "fixed-grip"),
                      help="expert: privileged scripted expert; mean-expert: its mean action sequence played open "
                           "loop; fixed-grip: that sequence with each grip force of --grips")
  parser.add_argument("--episodes", type=int, default=100, help="episodes, seeds first-seed .. first-seed + n - 1")
  parser.add_argument("--first-seed", type=int, default=0, help="seed of the first episode")
  parser.add_argument("--num-envs", type=int, default=50, help="episodes stepped together")
  parser.add_argument("--fingertips", default="gsmini,xela", help="the two fingertip sensors, comma-separated")
  parser.add_argument("--render", action="store_true",
                      help="render the tactile windows (no outcome depends on it; only for timing)")
  parser.add_argument("--grips", default="0.3,0.5,0.8,1.2,1.8,2.5,3.5,5",
                      help="grip forces (N) tried by --controller fixed-grip, comma-separated")
  parser.add_argument("--mean-over", type=int, default=50,
                      help="expert episodes (the demonstration seeds) averaged into the mean-expert sequence")
  parser.add_argument("--record", type=int, default=0, help="record this many expert demonstrations instead")
  parser.add_argument("--out", default=None, help="where --record writes the demonstrations (.npz)")
  args = parser.parse_args(argv)
  fingertips = tuple(args.fingertips.split(","))
  try:
    if args.record:
      if not args.out:
        parser.error("--record needs --out")
      recorded = demos.record_demos(args.task, args.record, fingertips=fingertips)
      demos.save_demos(args.out, recorded)
      print(json.dumps({"task": args.task, "demos": len(recorded), "out": args.out,
                        "steps": [len(d["actions"]) for d in recorded]}))
      return 0
    seeds = np.arange(args.first_seed, args.first_seed + args.episodes)
    kwargs = dict(num_envs=args.num_envs, fingertips=fingertips, render=args.render)
    if args.controller == "expert":
      results = {"expert": rollout.run_episodes(args.task, seeds, rollout.expert, **kwargs)}
    else:
      sequence = baselines.mean_expert_actions(args.task, demos.demo_seeds(0, args.mean_over), fingertips)
      if args.controller == "mean-expert":
        results = {"mean-expert": rollout.run_episodes(args.task, seeds, baselines.OpenLoop(sequence), **kwargs)}
      else:
        grips = [float(g) for g in args.grips.split(",")]
        _, by_grip = baselines.best_fixed_grip(args.task, seeds, grips, sequence, **kwargs)
        results = {f"fixed-grip {g:g} N": r for g, r in by_grip.items()}
  except ValueError as e:
    print(f"data_pipelines.envs: error: {e}", file=sys.stderr)
    return 2
  print(json.dumps({name: {k: r[k] for k in ("success_rate", "counts", "step_ms", "step_cpu_ms", "seconds")}
                    for name, r in results.items()}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
