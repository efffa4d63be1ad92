"""Command line of the contact sheet: one row per split of an HPT dataset (`data_pipelines.sim.preview`).

  python -m data_pipelines.preview DIR --out sheet.png [--seed N]
"""

from __future__ import annotations

import argparse
import sys

from data_pipelines.sim.preview import make_sheet


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m data_pipelines.preview", description=__doc__,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("dataset", help="HPT dataset directory")
  ap.add_argument("--out", default="sheet.png", help="PNG to write")
  ap.add_argument("--seed", type=int, default=0, help="which episodes to show")
  args = ap.parse_args(argv)
  print(make_sheet(args.dataset, args.out, args.seed))
  return 0


if __name__ == "__main__":
  sys.exit(main())
