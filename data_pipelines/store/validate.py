"""Checks an HPT dataset against its manifest and reports every problem with the file it concerns.

Usage: python -m data_pipelines.validate DIR [--quick]

Checks the manifest (keys, sensors, pairs, splits, statistics), every listed shard (shard.json
against the manifest; every array of the layout in `data_pipelines.store.hpt_store`: present, opens,
dtype, shape, row count; window rows inside the streams), and, unless --quick, reads every
shard file of every array, which finds truncated, corrupted (crc32c) and missing chunks. It
keeps going after a problem, so one run lists all of them. Exit status 1 if any error.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from data_pipelines.store import hpt_store, zarr_arrays
from data_pipelines.store.episode import FOLDS, SPLITS
from data_pipelines.store.zarr_arrays import StoreError
from htt_jax import sensors as sensor_registry


@dataclasses.dataclass(frozen=True)
class Problem:
  """path: the file or folder concerned; message: what is wrong; error: False for warnings."""

  path: str
  message: str
  error: bool = True

  def __str__(self) -> str:
    return f"{'ERROR' if self.error else 'warning'}: {self.path}: {self.message}"


class _Report:

  def __init__(self):
    self.problems: list[Problem] = []

  def add(self, path, message, error=True):
    self.problems.append(Problem(str(path), message, error))

  def store_error(self, e: StoreError):
    # StoreError messages start with the path they concern.
    text = str(e)
    path, _, message = text.partition(": ")
    self.add(path, message or text)


def _check_manifest(root: Path, report: _Report) -> dict | None:
  try:
    manifest = hpt_store.read_manifest(root)
  except StoreError as e:
    report.store_error(e)
    return None
  mpath = root / "manifest.json"
  for key in ("sensors", "pairs", "splits", "norm_stats", "shards", "counts"):
    if key not in manifest:
      report.add(mpath, f"missing key {key!r}")
  if any(k not in manifest for k in ("sensors", "pairs", "splits", "norm_stats", "shards")):
    return None
  for s, entry in manifest["sensors"].items():
    try:
      spec = sensor_registry.spec_from_dict(entry["spec"])
      shape = tuple(entry["frame_shape"])
      if spec.is_optical and (len(shape) != 3 or shape[-1] != 3):
        report.add(mpath, f"sensors.{s}.frame_shape {shape} is not (H, W, 3) for an optical sensor")
      if not spec.is_optical and shape != spec.frame_shape:
        report.add(mpath, f"sensors.{s}.frame_shape {shape} disagrees with its spec {spec.frame_shape}")
      if spec.name != s:
        report.add(mpath, f"sensors.{s}.spec.name is {spec.name!r}")
    except (KeyError, TypeError, ValueError) as e:
      report.add(mpath, f"sensors.{s}: invalid sensor entry ({type(e).__name__}: {e})")
      continue
    stats = manifest["norm_stats"].get(s)
    if stats is None:
      report.add(mpath, f"norm_stats has no entry for sensor {s!r}")
    else:
      mean, std = np.asarray(stats.get("mean", [])), np.asarray(stats.get("std", []))
      if len(mean) != shape[-1] or len(std) != shape[-1]:
        report.add(mpath, f"norm_stats.{s} has {len(mean)}/{len(std)} channels, frames have {shape[-1]}")
      elif not (np.all(np.isfinite(mean)) and np.all(std > 0)):
        report.add(mpath, f"norm_stats.{s}: mean must be finite and std > 0")
  for i, pair in enumerate(manifest["pairs"]):
    for s in pair:
      if s not in manifest["sensors"]:
        report.add(mpath, f"pairs[{i}] names unknown sensor {s!r} (sensors: {sorted(manifest['sensors'])})")
  for split, entry in manifest["splits"].items():
    if split not in SPLITS:
      report.add(mpath, f"splits.{split}: unknown split (known: {SPLITS})")
    if not entry.get("windows"):
      report.add(mpath, f"splits.{split}: empty split (0 windows)")
    for fold in entry.get("folds", {}):
      if fold not in FOLDS:
        report.add(mpath, f"splits.{split}.folds.{fold}: unknown fold (known: {FOLDS})")
    for s in entry.get("sensors", []):
      if s not in manifest["sensors"]:
        report.add(mpath, f"splits.{split}.sensors names unknown sensor {s!r}")
  if "pretrain" in manifest["splits"]:
    for pair in manifest["pairs"]:
      name = sensor_registry.pair_name(pair)
      if not manifest.get("pair_windows", {}).get(name, {}).get("pretrain"):
        report.add(mpath, f"pair_windows.{name}: pair has no windows in split 'pretrain'")
  return manifest


def _expected_arrays(shard: dict, frame_shapes: dict, dtypes: dict):
  """(relative path, shape tail, dtype, rows) of every array the layout puts in a shard."""
  c = shard["counts"]
  E, W, S, Nw = c["episodes"], c["windows"], len(shard["sensors"]), c["wrench_samples"]
  Ew = None  # labels/episodes rows are known only from labels/offsets
  out = [(f"episodes/{k}", (), dt, E) for k, dt in (("split", np.int8), ("fold", np.int8),
                                                     ("object_id", np.int32),
                                                     ("first_window", np.int64),
                                                     ("num_windows", np.int32))]
  out += [(f"windows/{k}", (), dt, W) for k, dt in (("episode", np.int32), ("start_time", np.float64),
                                                    ("split", np.int8), ("fold", np.int8),
                                                    ("object_id", np.int32))]
  out += [("windows/first_frame", (S,), np.int64, W), ("windows/reference", (S,), np.int32, W),
          ("windows/wrench", (S, 6), np.float32, W), ("windows/slip", (S,), np.int8, W)]
  out += [("labels/wrench", (6,), np.float32, Nw), ("labels/wrench_timestamps", (), np.float64, Nw),
          ("labels/slip", (), np.int8, Nw), ("labels/offsets", (), np.int64, None),
          ("labels/episodes", (), np.int32, Ew)]
  for s in shard["sensors"]:
    shape, dt = tuple(frame_shapes[s]), np.dtype(dtypes[s])
    n, es = c["frames"][s], c["sensor_episodes"][s]
    out += [(f"streams/{s}/frames", shape, dt, n), (f"streams/{s}/timestamps", (), np.float64, n),
            (f"streams/{s}/reference", shape, dt, es), (f"streams/{s}/offsets", (), np.int64, es + 1),
            (f"streams/{s}/episodes", (), np.int32, es)]
  return out


def _check_data(path: Path, store, report: _Report) -> None:
  """Reads the array shard file by shard file, reporting every unreadable one."""
  shard_rows = store.chunk_layout.write_chunk.shape[0]
  for start in range(0, store.shape[0], shard_rows):
    try:
      zarr_arrays.read_rows(str(path), store, start, min(start + shard_rows, store.shape[0]))
    except StoreError as e:
      report.add(zarr_arrays.chunk_file(str(path), store, start), str(e).split(": ", 1)[1])


def _check_shard(root: Path, name: str, listed: dict | None, manifest: dict | None,
                 report: _Report, check_data: bool) -> None:
  sdir = root / "shards" / name
  if not sdir.is_dir():
    report.add(sdir, "shard listed in manifest.json is missing")
    return
  try:
    shard = hpt_store._read_json(sdir / "shard.json", "shard summary")  # pylint: disable=protected-access
  except StoreError as e:
    report.store_error(e)
    return
  spath = sdir / "shard.json"
  frame_shapes, dtypes = shard.get("frame_shapes", {}), shard.get("dtypes", {})
  known = set(shard.get("sensors", []))
  if manifest is not None:
    msens = manifest["sensors"]
    for s in shard.get("sensors", []):
      if s not in msens:
        report.add(spath, f"sensor {s!r} is not in manifest.json sensors {sorted(msens)}")
        known.discard(s)
      elif list(frame_shapes.get(s, [])) != list(msens[s].get("frame_shape", [])):
        report.add(root / "manifest.json", f"sensors.{s}.frame_shape {msens[s].get('frame_shape')} "
                   f"disagrees with shard {name!r} ({frame_shapes.get(s)})")
      elif dtypes.get(s) != msens[s].get("dtype"):
        report.add(root / "manifest.json", f"sensors.{s}.dtype {msens[s].get('dtype')} disagrees "
                   f"with shard {name!r} ({dtypes.get(s)})")
    if listed is not None:
      for k in ("episodes", "windows"):
        if listed.get(k) != shard["counts"][k]:
          report.add(root / "manifest.json", f"shards[{name}].{k} = {listed.get(k)}, shard.json "
                     f"says {shard['counts'][k]}")
  streams_dir = sdir / "streams"
  if streams_dir.is_dir():
    for d in sorted(streams_dir.iterdir()):
      if d.is_dir() and d.name not in shard.get("sensors", []):
        report.add(d, f"unknown sensor folder {d.name!r} (not in shard.json sensors)")
  # Frame shapes: use the manifest's where it has the sensor, so a manifest that disagrees with
  # the arrays is reported against the arrays as well.
  if manifest is not None:
    frame_shapes = {s: manifest["sensors"][s].get("frame_shape", frame_shapes[s]) if s in manifest["sensors"]
                    else frame_shapes[s] for s in frame_shapes}
  stores = {}
  for rel, tail, dt, rows in _expected_arrays(shard, frame_shapes, dtypes):
    path = sdir / rel
    try:
      stores[rel] = zarr_arrays.open_array(path, shape_tail=tail, dtype=dt, rows=rows)
    except StoreError as e:
      report.store_error(e)
      continue
    if check_data:
      _check_data(path, stores[rel], report)
  _check_consistency(sdir, shard, stores, report)


def _check_consistency(sdir: Path, shard: dict, stores: dict, report: _Report) -> None:
  """Window rows must lie inside the streams; offsets must partition the streams."""
  def read(rel):
    try:
      return zarr_arrays.read_rows(str(sdir / rel), stores[rel], 0, stores[rel].shape[0])
    except (KeyError, StoreError):
      return None  # already reported
  first, refs = read("windows/first_frame"), read("windows/reference")
  for j, s in enumerate(shard.get("sensors", [])):
    offsets = read(f"streams/{s}/offsets")
    n = shard["counts"]["frames"][s]
    if offsets is not None and (len(offsets) == 0 or offsets[0] != 0 or offsets[-1] != n
                                or np.any(np.diff(offsets) < 0)):
      report.add(sdir / f"streams/{s}/offsets", f"offsets do not partition the {n} frames")
    spec = sensor_registry.spec_from_dict(shard["sensor_specs"][s])
    if first is not None and first.ndim == 2 and j < first.shape[1]:
      col = first[:, j]
      bad = (col >= 0) & (col + spec.frames_per_window > n)
      if np.any(bad):
        report.add(sdir / "windows/first_frame", f"{int(bad.sum())} windows of {s!r} run past the "
                   f"end of streams/{s}/frames ({n} rows)")
    if refs is not None and refs.ndim == 2 and j < refs.shape[1]:
      if np.any(refs[:, j] >= shard["counts"]["sensor_episodes"][s]):
        report.add(sdir / "windows/reference", f"reference rows of {s!r} out of range")


def validate(dataset_dir, check_data: bool = True) -> list[Problem]:
  """Every problem found in the dataset at `dataset_dir` (empty list: the dataset is sound)."""
  root = Path(dataset_dir)
  report = _Report()
  if not root.is_dir():
    report.add(root, "not a directory")
    return report.problems
  manifest = _check_manifest(root, report)
  on_disk = hpt_store.complete_shards(root)
  listed = {} if manifest is None else {sh.get("name"): sh for sh in manifest["shards"]}
  for name in (listed if manifest is not None else on_disk):
    _check_shard(root, name, listed.get(name), manifest, report, check_data)
  if manifest is not None:
    for name in on_disk:
      if name not in listed:
        report.add(root / "shards" / name, "complete shard not listed in manifest.json (run "
                   "finalize_dataset again to include it)", error=False)
  shards_dir = root / "shards"
  if shards_dir.is_dir():
    for d in sorted(shards_dir.iterdir()):
      if d.name.startswith(".tmp-"):
        report.add(d, "incomplete shard left by an interrupted writer (not part of the dataset; "
                   "safe to delete)", error=False)
  return report.problems
