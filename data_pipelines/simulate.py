"""Command line of HPT-sim: writes a simulated HPT dataset.

  python -m data_pipelines.simulate --out DIR --preset {tiny,small,large} --seed N [--workers N]

The dataset (all four splits, every sensor) is built in a temp folder next to DIR and renamed
to DIR when complete; `python -m data_pipelines.validate DIR` checks it.
"""

from __future__ import annotations

import argparse
import json
import sys

from data_pipelines.sim import simulator


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m data_pipelines.simulate", description=__doc__,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--out", required=True, help="dataset directory to create")
  ap.add_argument("--preset", default="small", choices=sorted(simulator.PRESETS), help="dataset size")
  ap.add_argument("--seed", type=int, default=0, help="random seed (the same seed gives identical arrays)")
  ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
  ap.add_argument("--overwrite", action="store_true", help="replace DIR if it exists")
  ap.add_argument("--no-progress", action="store_true", help="no progress bar")
  args = ap.parse_args(argv)
  try:
    path = simulator.generate(args.out, preset=args.preset, seed=args.seed, workers=args.workers,
                              progress=not args.no_progress, overwrite=args.overwrite)
  except FileExistsError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  from data_pipelines.store import hpt_store
  m = hpt_store.read_manifest(path)
  prov = m["provenance"]
  print(json.dumps({"dataset": str(path), "seconds": prov["seconds"], "counts": m["counts"],
                    "splits": {k: {"episodes": v["episodes"], "windows": v["windows"]}
                               for k, v in m["splits"].items()},
                    "slip_class_balance": prov["slip_class_balance"]}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
