"""Ingest real sensor recordings into the HPT store (`data_pipelines.ingest.recording`).

    python -m data_pipelines.ingest --spec recording.yaml --out DIR [--sensor-file my_sensor.py]
"""

from __future__ import annotations

import argparse
import json
import sys

from data_pipelines.ingest.logs import RecordingError
from data_pipelines.ingest.recording import ingest
from data_pipelines.ingest.spec import SpecError
from data_pipelines.store import hpt_store


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m data_pipelines.ingest", description=__doc__.split("\n\n")[0])
  parser.add_argument("--spec", required=True, help="recording spec (YAML), see examples/recording.yaml")
  parser.add_argument("--out", required=True, help="dataset directory to create (or extend with --append)")
  parser.add_argument("--sensor-file", action="append", default=[],
                      help="Python file that registers sensors (htt_jax.sensors.register); repeatable")
  parser.add_argument("--append", action="store_true", help="add this recording as a shard of an existing dataset")
  parser.add_argument("--shard", default=None, help="shard name (default: the spec's name)")
  parser.add_argument("--quiet", action="store_true", help="no progress bar")
  args = parser.parse_args(argv)
  try:
    summary = ingest(args.spec, args.out, sensor_files=args.sensor_file, append=args.append,
                     shard=args.shard, progress=not args.quiet)
  except (SpecError, RecordingError, FileExistsError, hpt_store.StoreError) as e:
    print(f"ingest: error: {e}", file=sys.stderr)
    return 2
  print(f"ingested {summary['episodes']} episodes into {summary['out']}: {summary['windows']} windows, "
        f"{summary['windows_dropped']} dropped as not aligned "
        f"({', '.join(f'{s}: {n}' for s, n in summary['dropped_by_sensor'].items())})", file=sys.stderr)
  print(json.dumps({k: v for k, v in summary.items() if k != "per_episode"}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
