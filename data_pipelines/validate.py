"""Checks an HPT dataset against its manifest and lists every problem with the file it concerns.

  python -m data_pipelines.validate DIR [--quick] [--json]

Lists every problem of an HPT dataset with the file it concerns (`data_pipelines.store.validate`);
exit status 1 if any is an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from data_pipelines.store.validate import validate


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("dataset_dir", help="HPT dataset directory")
  parser.add_argument("--quick", action="store_true", help="skip reading the chunk data")
  parser.add_argument("--json", action="store_true", help="print the problems as JSON")
  args = parser.parse_args(argv)
  problems = validate(args.dataset_dir, check_data=not args.quick)
  errors = sum(p.error for p in problems)
  if args.json:
    print(json.dumps([dataclasses.asdict(p) for p in problems], indent=1))
  else:
    for p in problems:
      print(p)
    print(f"{args.dataset_dir}: {errors} errors, {len(problems) - errors} warnings")
  return 1 if errors else 0


if __name__ == "__main__":
  sys.exit(main())
