"""The HPT store: paired heterogeneous tactile streams on disk as zarr v3 arrays (tensorstore).

Layout (schema version 1). Everything below is plain JSON or a zarr v3 array, so the data opens
with tensorstore alone (`ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": P}})`)
or with zarr-python; nothing needs this module.

    DATASET/
      manifest.json                 written LAST by `finalize_dataset`; its presence makes DATASET a
                                    dataset. Keys: format ("hpt"), schema_version, window_seconds,
                                    sensors {name: {spec (SensorSpec as a dict), frame_shape (as
                                    stored), dtype, rate_hz, frames_per_window}}, pairs [[a, b]],
                                    splits {split: {episodes, windows, sensors, folds {fold: {episodes,
                                    windows}}}}, pair_windows {"a+b": {split: windows}}, counts,
                                    norm_stats {sensor: {mean [C], std [C], count, source}}, shards
                                    [{name, episodes, windows}], vocab {splits, folds, slip_classes},
                                    provenance {...}, sha256 (of the rest: see `CHECKSUM_KEY`).
      shards/<shard>/               one writer's output, complete or absent (written into
                                    shards/.tmp-* and renamed into place), never edited.
        shard.json                  sensors (the column order of the [W, S] window arrays below),
                                    sensor_specs, frame_shapes, dtypes, counts, per-split per-sensor
                                    normalisation sums (count, mean, m2), and the episode table's
                                    text columns: episode_id, object_name, motion, sensors (per row);
                                    sha256 as in manifest.json.
        episodes/split      [E] int8    index into vocab.splits
        episodes/fold       [E] int8    index into vocab.folds
        episodes/object_id  [E] int32   classification label, -1 if none
        episodes/first_window [E] int64, episodes/num_windows [E] int32   rows of windows/*
        streams/<sensor>/frames      [N, H, W, 3] uint8 (optical) or [N, C] float32 (taxel): every
                                    episode's frames of this sensor, concatenated in episode order
        streams/<sensor>/timestamps  [N] float64 seconds
        streams/<sensor>/offsets     [E_s + 1] int64: episode k's frames are rows
                                    offsets[k]:offsets[k+1]
        streams/<sensor>/episodes    [E_s] int32: the episode row of sensor-episode k
        streams/<sensor>/reference   [E_s, *frame_shape]: non-contact frame of sensor-episode k
        labels/wrench            [N_w, 6] float32 (fx, fy, fz in N; tx, ty, tz in N*m)
        labels/wrench_timestamps [N_w] float64 s;  labels/slip [N_w] int8 (vocab.slip_classes, -1
                                    unlabelled);  labels/offsets [E_w + 1] int64, labels/episodes
                                    [E_w] int32 as for streams
        windows/episode     [W] int32   episode row
        windows/start_time  [W] float64 s
        windows/split [W] int8, windows/fold [W] int8, windows/object_id [W] int32
        windows/first_frame [W, S] int64  row in streams/<sensor>/frames of the window's first frame,
                                    -1 if the episode lacks the sensor. The window of sensor s is
                                    rows first_frame .. first_frame + frames_per_window - 1: the
                                    frames_per_window consecutive frames from the first timestamp
                                    >= start_time - 1e-6 s (0.2 s: 4 optical, 20 xela, 40 tac02).
                                    A window's pair is the set of sensors with first_frame >= 0.
        windows/reference   [W, S] int32  row in streams/<sensor>/reference, -1 if absent
        windows/wrench      [W, S, 6] float32  F/T sample nearest the window's last frame time of
                                    sensor s; NaN if the episode has no wrench
        windows/slip        [W, S] int8   slip class of that sample; -1 if none

Arrays are chunked along their first axis, compressed (blosc lz4) and checksummed (crc32c on
every chunk and every shard index, see `zarr_arrays`). Every chunk is stored, so a plain reader
should open with `"fill_missing_data_reads": False` to turn a missing chunk into an error
instead of zeros. Every folder also has a zarr.json group node so zarr-python can walk the
hierarchy. A window of sensor s in shard k is read as
`frames[first_frame[w, j] : first_frame[w, j] + frames_per_window]` with
j = shard.json["sensors"].index(s), minus `reference[windows/reference[w, j]]`.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import tensorstore as ts

from data_pipelines.store import temp_siblings, zarr_arrays
from data_pipelines.store.channel_stats import ChannelStats
from data_pipelines.store.episode import FOLDS, SLIP_CLASSES, SPLITS, Episode
from data_pipelines.store.zarr_arrays import StoreError
from htt_jax import sensors as sensor_registry
from htt_jax.sensors import WINDOW_SECONDS, SensorSpec

SCHEMA_VERSION = 1
FORMAT = "hpt"
# Window starts are matched to frame timestamps with this slack, so a start computed as
# 0.1 and a timestamp stored as 0.09999999999 still pick the same frame.
TIME_TOLERANCE_S = 1e-6
# Frames per block when accumulating normalisation sums (bounds float64 temporaries).
_STATS_BLOCK = 16
_SHARD_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


# manifest.json and shard.json carry the SHA-256 of their own content under this key, so a
# damaged byte (which JSON would often still parse, e.g. one digit of a statistic) is an error.
CHECKSUM_KEY = "sha256"


def _digest(obj) -> str:
  """SHA-256 of the canonical JSON of `obj` (sorted keys, no spaces)."""
  return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _write_json_atomic(path: Path, obj) -> None:
  """Writes JSON with its checksum to `path` through a temp file, fsync and rename: readers see
  old or new."""
  obj = json.loads(json.dumps(obj))  # the checksum covers what a reader parses back
  obj[CHECKSUM_KEY] = _digest(obj)
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=1)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def _fsync_dir(path: Path) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


def _write_group(path: Path, attributes: dict | None = None) -> None:
  path.mkdir(parents=True, exist_ok=True)
  node = {"zarr_format": 3, "node_type": "group", "attributes": attributes or {}}
  (path / "zarr.json").write_text(json.dumps(node))


def _read_json(path: Path, what: str) -> dict:
  """The parsed file without its checksum; StoreError naming `path` if it is missing, not JSON,
  or its content does not match its checksum (files written before checksums have none)."""
  if not path.exists():
    raise StoreError(f"{path}: missing {what}")
  try:
    with open(path) as f:
      obj = json.load(f)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise StoreError(f"{path}: {what} is not valid JSON: {e}") from None
  if isinstance(obj, dict) and CHECKSUM_KEY in obj:
    want = obj.pop(CHECKSUM_KEY)
    if _digest(obj) != want:
      raise StoreError(f"{path}: {what} does not match its {CHECKSUM_KEY} checksum: the file was "
                       f"changed after it was written (damaged, or edited by hand)")
  return obj


# ---------------------------------------------------------------------------------------------
# Writing


class _SensorStream:
  """One sensor's frames, timestamps and references within a shard being written."""

  def __init__(self, root: Path, spec: SensorSpec, frame_shape: tuple[int, ...], dtype):
    self.spec, self.frame_shape, self.dtype = spec, frame_shape, np.dtype(dtype)
    folder = root / "streams" / spec.name
    _write_group(folder)
    self.frames = zarr_arrays.RowAppender(folder / "frames", frame_shape, dtype)
    self.timestamps = zarr_arrays.RowAppender(folder / "timestamps", (), np.float64)
    self.reference = zarr_arrays.RowAppender(folder / "reference", frame_shape, dtype)
    self.folder = folder
    self.offsets = [0]
    self.episodes: list[int] = []

  def close(self) -> None:
    self.frames.close()
    self.timestamps.close()
    self.reference.close()
    zarr_arrays.write_array(self.folder / "offsets", np.asarray(self.offsets, np.int64))
    zarr_arrays.write_array(self.folder / "episodes", np.asarray(self.episodes, np.int32))


class _ShardWriter:
  """Accumulates episodes into the arrays of one shard folder (see the module docstring)."""

  def __init__(self, root: Path, shard_name: str):
    self.root, self.name = root, shard_name
    _write_group(root)
    for group in ("streams", "labels", "episodes", "windows"):
      _write_group(root / group)
    self.streams: dict[str, _SensorStream] = {}
    self.wrench = zarr_arrays.RowAppender(root / "labels" / "wrench", (6,), np.float32)
    self.wrench_ts = zarr_arrays.RowAppender(root / "labels" / "wrench_timestamps", (), np.float64)
    self.slip = zarr_arrays.RowAppender(root / "labels" / "slip", (), np.int8)
    self.wrench_offsets, self.wrench_episodes = [0], []
    self.ep_cols = {k: [] for k in ("split", "fold", "object_id", "first_window", "num_windows")}
    self.ep_text = {k: [] for k in ("episode_id", "object_name", "motion", "sensors")}
    # Per window: scalar columns plus a per-sensor dict (the sensor column order is fixed at close).
    self.win_cols = {k: [] for k in ("episode", "start_time", "split", "fold", "object_id")}
    self.win_sensor: list[dict[str, tuple[int, int, np.ndarray, int]]] = []
    self.stats: dict[str, dict[str, ChannelStats]] = {}
    self.ids: set[str] = set()

  def _stream(self, where: str, s: str, frames: np.ndarray) -> _SensorStream:
    try:
      spec = sensor_registry.get(s)
    except KeyError as e:
      raise KeyError(f"{where}: {e.args[0]}") from None
    if spec.is_optical:
      if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"{where}: optical sensor {s!r} needs uint8 frames [T, H, W, 3], got "
                         f"{frames.dtype} {frames.shape}")
    elif frames.ndim != 2 or frames.shape[-1] != spec.channels:
      raise ValueError(f"{where}: taxel sensor {s!r} needs frames [T, {spec.channels}], got "
                       f"{frames.shape}")
    shape = tuple(frames.shape[1:])
    if s not in self.streams:
      dtype = np.uint8 if spec.is_optical else np.float32
      self.streams[s] = _SensorStream(self.root, spec, shape, dtype)
    elif self.streams[s].frame_shape != shape:
      raise ValueError(f"{where}: sensor {s!r} frames are {shape} but earlier episodes of shard "
                       f"{self.name!r} have {self.streams[s].frame_shape}")
    return self.streams[s]

  def add(self, ep: Episode) -> None:
    where = f"shard {self.name!r}, episode {ep.episode_id!r}"
    if not isinstance(ep, Episode):
      raise TypeError(f"shard {self.name!r}: expected an Episode, got {type(ep).__name__}")
    if ep.episode_id in self.ids:
      raise ValueError(f"{where}: episode_id appears twice in this shard")
    if not ep.sensors:
      raise ValueError(f"{where}: episode has no sensors")
    starts = np.asarray(ep.window_starts, np.float64).reshape(-1)
    row = len(self.ep_text["episode_id"])
    first_window = len(self.win_cols["episode"])
    # Validate everything and compute window rows before anything is appended, so a bad
    # episode raises without leaving half of itself in the shard.
    prepared = {}
    for s in ep.sensors:
      frames = np.asarray(ep.frames[s])
      stream = self._stream(where, s, frames)
      if stream.dtype == np.float32:
        frames = frames.astype(np.float32, copy=False)
      ref = np.asarray(ep.reference[s]).astype(stream.dtype, copy=False)
      if ref.shape != stream.frame_shape:
        raise ValueError(f"{where}: sensor {s!r} reference has shape {ref.shape}, frames have "
                         f"{stream.frame_shape}")
      ts_s = np.asarray(ep.timestamps[s], np.float64)
      fpw = stream.spec.frames_per_window
      local = np.searchsorted(ts_s, starts - TIME_TOLERANCE_S, side="left")
      for start, idx in zip(starts, local):
        if idx + fpw > len(ts_s):
          raise ValueError(f"{where}: window at {start:.4f} s needs {fpw} {s!r} frames from frame "
                           f"{idx}, but the episode has {len(ts_s)} frames")
      prepared[s] = (frames, ref, ts_s, local, fpw)
    have_wrench = ep.wrench is not None
    if have_wrench:
      wrench = np.asarray(ep.wrench, np.float32)
      wrench_ts = np.asarray(ep.wrench_timestamps, np.float64)
      if wrench.ndim != 2 or wrench.shape[1] != 6 or not len(wrench):
        raise ValueError(f"{where}: wrench must be [T_w>0, 6], got {wrench.shape}")
      if np.any(np.diff(wrench_ts) <= 0):
        raise ValueError(f"{where}: wrench_timestamps are not strictly increasing")
      slip = (np.full(len(wrench), -1, np.int8) if ep.slip is None
              else np.asarray(ep.slip).astype(np.int8))
      if np.any((slip < -1) | (slip >= len(SLIP_CLASSES))):
        raise ValueError(f"{where}: slip classes must be in [-1, {len(SLIP_CLASSES)})")

    per_window = [dict() for _ in starts]
    for s, (frames, ref, ts_s, local, fpw) in prepared.items():
      stream = self.streams[s]
      base = stream.frames.append(frames)
      stream.timestamps.append(ts_s)
      ref_row = stream.reference.append(ref[None])
      stream.offsets.append(stream.frames.rows)
      stream.episodes.append(row)
      split_stats = self.stats.setdefault(ep.split, {})
      acc = split_stats.get(s, ChannelStats.empty(stream.frame_shape[-1]))
      ref32 = ref.astype(np.float32)
      for i in range(0, len(frames), _STATS_BLOCK):
        acc = acc.merge(ChannelStats.of(frames[i:i + _STATS_BLOCK].astype(np.float32) - ref32))
      split_stats[s] = acc
      for w, idx in enumerate(local):
        label = (np.full(6, np.nan, np.float32), -1)
        if have_wrench:
          k = _nearest(wrench_ts, ts_s[idx + fpw - 1])
          label = (wrench[k], int(slip[k]))
        per_window[w][s] = (int(base + idx), int(ref_row), label[0], label[1])
    if have_wrench:
      self.wrench.append(wrench)
      self.wrench_ts.append(wrench_ts)
      self.slip.append(slip)
      self.wrench_offsets.append(self.wrench.rows)
      self.wrench_episodes.append(row)

    self.ids.add(ep.episode_id)
    split_code, fold_code = SPLITS.index(ep.split), FOLDS.index(ep.fold)
    for k, v in (("split", split_code), ("fold", fold_code), ("object_id", int(ep.object_id)),
                 ("first_window", first_window), ("num_windows", len(starts))):
      self.ep_cols[k].append(v)
    for k, v in (("episode_id", ep.episode_id), ("object_name", ep.object_name),
                 ("motion", ep.motion), ("sensors", list(ep.sensors))):
      self.ep_text[k].append(v)
    for start, sensor_rows in zip(starts, per_window):
      for k, v in (("episode", row), ("start_time", float(start)), ("split", split_code),
                   ("fold", fold_code), ("object_id", int(ep.object_id))):
        self.win_cols[k].append(v)
      self.win_sensor.append(sensor_rows)

  def close(self) -> dict:
    """Writes the tables and shard.json; returns the shard summary."""
    for stream in self.streams.values():
      stream.close()
    self.wrench.close()
    self.wrench_ts.close()
    self.slip.close()
    zarr_arrays.write_array(self.root / "labels" / "offsets", np.asarray(self.wrench_offsets, np.int64))
    zarr_arrays.write_array(self.root / "labels" / "episodes", np.asarray(self.wrench_episodes, np.int32))
    dtypes = {"split": np.int8, "fold": np.int8, "object_id": np.int32, "first_window": np.int64,
              "num_windows": np.int32}
    for k, v in self.ep_cols.items():
      zarr_arrays.write_array(self.root / "episodes" / k, np.asarray(v, dtypes[k]))
    names = sorted(self.streams)
    n_win = len(self.win_sensor)
    first = np.full((n_win, len(names)), -1, np.int64)
    ref = np.full((n_win, len(names)), -1, np.int32)
    wrench = np.full((n_win, len(names), 6), np.nan, np.float32)
    slip = np.full((n_win, len(names)), -1, np.int8)
    for w, sensor_rows in enumerate(self.win_sensor):
      for s, (f, r, wr, sl) in sensor_rows.items():
        j = names.index(s)
        first[w, j], ref[w, j], wrench[w, j], slip[w, j] = f, r, wr, sl
    win_dtypes = {"episode": np.int32, "start_time": np.float64, "split": np.int8, "fold": np.int8,
                  "object_id": np.int32}
    for k, v in self.win_cols.items():
      zarr_arrays.write_array(self.root / "windows" / k, np.asarray(v, win_dtypes[k]))
    for k, v in (("first_frame", first), ("reference", ref), ("wrench", wrench), ("slip", slip)):
      zarr_arrays.write_array(self.root / "windows" / k, v)

    by_split: dict[str, dict] = {}
    for split_code, fold_code, n in zip(self.ep_cols["split"], self.ep_cols["fold"],
                                        self.ep_cols["num_windows"]):
      entry = by_split.setdefault(SPLITS[split_code], {"episodes": 0, "windows": 0, "folds": {}})
      fold = entry["folds"].setdefault(FOLDS[fold_code], {"episodes": 0, "windows": 0})
      for d in (entry, fold):
        d["episodes"] += 1
        d["windows"] += int(n)
    sensor_sets: dict[str, dict[str, int]] = {}
    for split_code, ep_sensors, n in zip(self.ep_cols["split"], self.ep_text["sensors"],
                                         self.ep_cols["num_windows"]):
      key = "+".join(sorted(ep_sensors))
      counts = sensor_sets.setdefault(key, {})
      counts[SPLITS[split_code]] = counts.get(SPLITS[split_code], 0) + int(n)
    summary = {
        "schema_version": SCHEMA_VERSION,
        "shard": self.name,
        "sensors": names,
        "sensor_specs": {s: dataclasses.asdict(self.streams[s].spec) for s in names},
        "frame_shapes": {s: list(self.streams[s].frame_shape) for s in names},
        "dtypes": {s: str(self.streams[s].dtype) for s in names},
        "counts": {"episodes": len(self.ep_text["episode_id"]), "windows": n_win,
                   "frames": {s: self.streams[s].frames.rows for s in names},
                   "sensor_episodes": {s: len(self.streams[s].episodes) for s in names},
                   "wrench_samples": self.wrench.rows, "by_split": by_split,
                   "sensor_sets": sensor_sets},
        "stats": {split: {s: st.to_json() for s, st in per.items()}
                  for split, per in self.stats.items()},
    }
    _write_json_atomic(self.root / "shard.json", {**summary, "episodes": self.ep_text})
    return summary


def _nearest(sorted_t: np.ndarray, t: float) -> int:
  """Index of the element of `sorted_t` nearest to `t` (ties go to the earlier sample)."""
  k = int(np.searchsorted(sorted_t, t))
  if k == 0:
    return 0
  if k == len(sorted_t):
    return k - 1
  return k - 1 if t - sorted_t[k - 1] <= sorted_t[k] - t else k


def write_shard(dataset_dir, shard_name: str, episodes: Iterable[Episode]) -> dict:
  """Writes one shard of episodes, atomically, into `dataset_dir/shards/<shard_name>/`.

  Episodes are consumed one at a time (a generator is fine): at most one shard file of rows per
  array is buffered. The shard is written into `shards/.tmp-*` and renamed into place only when
  complete, so a crash leaves no shard that looks whole. Several processes may write different
  shards of one dataset at once. Sensors must be registered (`htt_jax.sensors`); optical frames
  are stored as given (uint8), taxel frames as float32.

  Args:
    dataset_dir: the dataset directory (created if missing).
    shard_name: folder name of the shard: letters, digits, '_', '-', '.'; must be new.
    episodes: the episodes, any iterable.

  Returns:
    The shard summary (also in shard.json): sensors, frame shapes, counts per split and fold,
    windows per sensor set, and per-split per-sensor normalisation sums (count, mean, m2 of
    reference-subtracted frames).

  Raises:
    FileExistsError if the shard exists; ValueError/KeyError naming the episode on bad input.
  """
  if not _SHARD_NAME.match(shard_name or ""):
    raise ValueError(f"shard name {shard_name!r} must match {_SHARD_NAME.pattern}")
  shards_dir = Path(dataset_dir) / "shards"
  shards_dir.mkdir(parents=True, exist_ok=True)
  final = shards_dir / shard_name
  if final.exists():
    raise FileExistsError(f"{final}: shard already exists (shards are never edited)")
  tmp = temp_siblings.new(shards_dir, f".tmp-{shard_name}-")
  try:
    writer = _ShardWriter(tmp, shard_name)
    for ep in episodes:
      writer.add(ep)
    summary = writer.close()
    _fsync_dir(tmp)
    try:
      os.rename(tmp, final)
    except OSError:
      raise FileExistsError(f"{final}: shard was created by another writer meanwhile") from None
    _fsync_dir(shards_dir)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return summary


def complete_shards(dataset_dir) -> list[str]:
  """Names of the complete shards on disk (folders with shard.json, temp folders skipped)."""
  shards_dir = Path(dataset_dir) / "shards"
  if not shards_dir.is_dir():
    return []
  return sorted(d.name for d in shards_dir.iterdir()
                if d.is_dir() and not d.name.startswith(".") and (d / "shard.json").exists())


def finalize_dataset(dataset_dir, *, pairs: Sequence[Sequence[str]], provenance: dict) -> dict:
  """Builds manifest.json from all complete shards and writes it atomically, last.

  Normalisation statistics per sensor: per-channel mean/std of reference-subtracted frames over
  the `pretrain` split where it holds the sensor, else over all of the sensor's data. Calling
  it again after adding shards rewrites the manifest for the larger dataset.

  Args:
    dataset_dir: the dataset directory.
    pairs: the sensor pairs pretraining uses, e.g. `htt_jax.sensors.PAIRS`.
    provenance: JSON-able description of where the data came from (simulator config, seed,
      recording sessions, code version...).

  Returns:
    The manifest dict.
  """
  root = Path(dataset_dir)
  names = complete_shards(root)
  if not names:
    raise StoreError(f"{root / 'shards'}: no complete shards to finalize")
  sensor_entries: dict[str, dict] = {}
  owner: dict[str, str] = {}
  episode_owner: dict[str, str] = {}
  stats: dict[str, dict[str, ChannelStats]] = {}
  splits: dict[str, dict] = {}
  sensor_sets: dict[str, dict[str, int]] = {}
  shard_list = []
  frames_total: dict[str, int] = {}
  for name in names:
    path = root / "shards" / name / "shard.json"
    shard = _read_json(path, "shard summary")
    if shard.get("schema_version") != SCHEMA_VERSION:
      raise StoreError(f"{path}: schema_version {shard.get('schema_version')!r}, this code reads "
                       f"{SCHEMA_VERSION}")
    for s in shard["sensors"]:
      entry = {"spec": shard["sensor_specs"][s], "frame_shape": shard["frame_shapes"][s],
               "dtype": shard["dtypes"][s]}
      if s in sensor_entries and sensor_entries[s] != entry:
        raise StoreError(f"{path}: sensor {s!r} is stored as {entry} here but as "
                         f"{sensor_entries[s]} in shard {owner[s]!r}")
      sensor_entries.setdefault(s, entry)
      owner.setdefault(s, name)
      frames_total[s] = frames_total.get(s, 0) + shard["counts"]["frames"][s]
    for eid in shard["episodes"]["episode_id"]:
      if eid in episode_owner:
        raise StoreError(f"{path}: episode {eid!r} is also in shard {episode_owner[eid]!r}")
      episode_owner[eid] = name
    for split, per in shard["stats"].items():
      for s, st in per.items():
        acc = stats.setdefault(split, {}).get(s, ChannelStats.empty(len(st["mean"])))
        stats[split][s] = acc.merge(ChannelStats.from_json(st))
    for split, c in shard["counts"]["by_split"].items():
      entry = splits.setdefault(split, {"episodes": 0, "windows": 0, "sensors": set(), "folds": {}})
      entry["episodes"] += c["episodes"]
      entry["windows"] += c["windows"]
      for fold, fc in c["folds"].items():
        fe = entry["folds"].setdefault(fold, {"episodes": 0, "windows": 0})
        fe["episodes"] += fc["episodes"]
        fe["windows"] += fc["windows"]
    for key, per_split in shard["counts"]["sensor_sets"].items():
      for split, n in per_split.items():
        sensor_sets.setdefault(key, {})
        sensor_sets[key][split] = sensor_sets[key].get(split, 0) + n
        splits[split]["sensors"].update(key.split("+"))
    shard_list.append({"name": name, "episodes": shard["counts"]["episodes"],
                       "windows": shard["counts"]["windows"]})

  pairs = [list(p) for p in pairs]
  for p in pairs:
    for s in p:
      if s not in sensor_entries:
        raise KeyError(f"{root}: pair {sensor_registry.pair_name(p)!r} names sensor {s!r}, which no "
                       f"shard holds; sensors in the data: {sorted(sensor_entries)}")
  pair_windows = {}
  for p in pairs:
    counts = {}
    for key, per_split in sensor_sets.items():
      if set(p) <= set(key.split("+")):
        for split, n in per_split.items():
          counts[split] = counts.get(split, 0) + n
    pair_windows[sensor_registry.pair_name(p)] = counts

  norm_stats = {}
  for s in sorted(sensor_entries):
    pre = stats.get("pretrain", {}).get(s)
    if pre is not None and pre.count:
      acc, source = pre, "pretrain"
    else:
      acc = ChannelStats.empty(sensor_entries[s]["frame_shape"][-1])
      for per in stats.values():
        if s in per:
          acc = acc.merge(per[s])
      source = "all"
    mean, std = acc.mean_std()
    norm_stats[s] = {"mean": mean.tolist(), "std": std.tolist(), "count": int(acc.count),
                     "source": source}

  sensors_json = {}
  for s in sorted(sensor_entries):
    spec = sensor_registry.spec_from_dict(sensor_entries[s]["spec"])
    sensors_json[s] = {**sensor_entries[s], "rate_hz": spec.rate_hz,
                       "frames_per_window": spec.frames_per_window}
  manifest = {
      "format": FORMAT,
      "schema_version": SCHEMA_VERSION,
      "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
      "window_seconds": WINDOW_SECONDS,
      "sensors": sensors_json,
      "pairs": pairs,
      "splits": {k: {**v, "sensors": sorted(v["sensors"])} for k, v in sorted(splits.items())},
      "pair_windows": pair_windows,
      "counts": {"shards": len(names), "episodes": sum(s["episodes"] for s in shard_list),
                 "windows": sum(s["windows"] for s in shard_list), "frames": frames_total},
      "norm_stats": norm_stats,
      "shards": shard_list,
      "vocab": {"splits": list(SPLITS), "folds": list(FOLDS), "slip_classes": list(SLIP_CLASSES)},
      "provenance": provenance,
  }
  _write_json_atomic(root / "manifest.json", manifest)
  return manifest


# ---------------------------------------------------------------------------------------------
# Reading


@dataclasses.dataclass
class Window:
  """One window as stored.

  Attributes:
    frames: sensor -> raw frames [T_s, *frame_shape] (uint8 optical, float32 taxel), bit-exact.
    reference: sensor -> the episode's non-contact frame [*frame_shape].
    object_id: classification label or -1.
    wrench: [6] float32 (N, N*m) F/T sample nearest the label sensor's last frame time; NaN if none.
    slip: slip class index at that sample, -1 if none.
    episode_id, split, fold, start_time (s): where the window comes from.
  """

  frames: dict[str, np.ndarray]
  reference: dict[str, np.ndarray]
  object_id: int
  wrench: np.ndarray
  slip: int
  episode_id: str
  split: str
  fold: str
  start_time: float


class HPTDataset:
  """A finalized HPT dataset opened for reading (see `open_dataset`).

  Small tables (window index, episode table) live in memory; frames are read per window as
  tensorstore slices. Picklable: tensorstore handles are reopened lazily in each process.

  Attributes:
    path: the dataset directory.
    manifest: the parsed manifest.json.
    sensor_specs: sensor -> SensorSpec as recorded in the manifest.
    frame_shapes: sensor -> stored frame shape.
    norm_stats: sensor -> (mean [C], std [C]) float32.
    sensor_names: sorted sensors; the column order of `first_frame` and friends.
  """

  def __init__(self, path, manifest: dict):
    self.path = Path(path)
    self.manifest = manifest
    mpath = self.path / "manifest.json"
    try:
      self.sensor_names = sorted(manifest["sensors"])
      self.sensor_specs = {s: sensor_registry.spec_from_dict(manifest["sensors"][s]["spec"])
                           for s in self.sensor_names}
      self.frame_shapes = {s: tuple(manifest["sensors"][s]["frame_shape"]) for s in self.sensor_names}
      self.dtypes = {s: np.dtype(manifest["sensors"][s]["dtype"]) for s in self.sensor_names}
      self.norm_stats = {s: (np.asarray(manifest["norm_stats"][s]["mean"], np.float32),
                             np.asarray(manifest["norm_stats"][s]["std"], np.float32))
                         for s in self.sensor_names}
      self.shard_names = [sh["name"] for sh in manifest["shards"]]
      self.pairs = [tuple(p) for p in manifest["pairs"]]
    except (KeyError, TypeError, ValueError) as e:
      raise StoreError(f"{mpath}: malformed manifest ({type(e).__name__}: {e})") from None
    for s in self.sensor_names:
      if self.frame_shapes[s][-1] != len(self.norm_stats[s][0]):
        raise StoreError(f"{mpath}: norm_stats.{s} has {len(self.norm_stats[s][0])} channels, "
                         f"sensors.{s}.frame_shape {self.frame_shapes[s]}")
    self._load_tables()
    self._handles: dict = {}
    self._pid = os.getpid()

  def _load_tables(self) -> None:
    col = {s: j for j, s in enumerate(self.sensor_names)}
    S = len(self.sensor_names)
    parts = {k: [] for k in ("shard", "row", "episode", "start_time", "split", "fold", "object_id",
                             "first_frame", "reference", "wrench", "slip")}
    self.episode_ids: list[str] = []
    episode_base = 0
    for i, name in enumerate(self.shard_names):
      sdir = self.path / "shards" / name
      shard = _read_json(sdir / "shard.json", "shard summary")
      listed = self.manifest["shards"][i]
      if shard["counts"]["windows"] != listed["windows"]:
        raise StoreError(f"{sdir / 'shard.json'}: {shard['counts']['windows']} windows, but "
                         f"manifest.json shards[{i}] says {listed['windows']}")
      for s in shard["sensors"]:
        if s not in col:
          raise StoreError(f"{sdir / 'shard.json'}: sensor {s!r} is not in manifest.json sensors "
                           f"{self.sensor_names}")
        if tuple(shard["frame_shapes"][s]) != self.frame_shapes[s]:
          raise StoreError(f"{sdir / 'shard.json'}: sensor {s!r} frames are "
                           f"{tuple(shard['frame_shapes'][s])}, manifest.json sensors.{s}.frame_shape "
                           f"says {self.frame_shapes[s]}")
        # Opening checks the array's own metadata against the manifest (rows, shape, dtype).
        zarr_arrays.open_array(sdir / "streams" / s / "frames", shape_tail=self.frame_shapes[s],
                               dtype=self.dtypes[s], rows=shard["counts"]["frames"][s])
      W = shard["counts"]["windows"]
      read = lambda k, **e: zarr_arrays.read_all(sdir / "windows" / k, rows=W, **e)
      cols = [col[s] for s in shard["sensors"]]
      first = np.full((W, S), -1, np.int64)
      ref = np.full((W, S), -1, np.int32)
      wrench = np.full((W, S, 6), np.nan, np.float32)
      slip = np.full((W, S), -1, np.int8)
      k = len(cols)
      first[:, cols] = read("first_frame", shape_tail=(k,), dtype=np.int64)
      ref[:, cols] = read("reference", shape_tail=(k,), dtype=np.int32)
      wrench[:, cols] = read("wrench", shape_tail=(k, 6), dtype=np.float32)
      slip[:, cols] = read("slip", shape_tail=(k,), dtype=np.int8)
      for j, s in zip(cols, shard["sensors"]):
        have = first[:, j] >= 0
        fpw = self.sensor_specs[s].frames_per_window
        if np.any(first[have, j] + fpw > shard["counts"]["frames"][s]):
          raise StoreError(f"{sdir / 'windows' / 'first_frame'}: windows of {s!r} run past the end "
                           f"of streams/{s}/frames ({shard['counts']['frames'][s]} rows)")
      parts["first_frame"].append(first)
      parts["reference"].append(ref)
      parts["wrench"].append(wrench)
      parts["slip"].append(slip)
      parts["shard"].append(np.full(W, i, np.int32))
      parts["row"].append(np.arange(W, dtype=np.int64))
      parts["episode"].append(read("episode", shape_tail=(), dtype=np.int32).astype(np.int64)
                              + episode_base)
      parts["start_time"].append(read("start_time", shape_tail=(), dtype=np.float64))
      parts["split"].append(read("split", shape_tail=(), dtype=np.int8))
      parts["fold"].append(read("fold", shape_tail=(), dtype=np.int8))
      parts["object_id"].append(read("object_id", shape_tail=(), dtype=np.int32))
      self.episode_ids += shard["episodes"]["episode_id"]
      episode_base += shard["counts"]["episodes"]
    empty = {"first_frame": (0, S), "reference": (0, S), "wrench": (0, S, 6), "slip": (0, S)}
    for k, v in parts.items():
      setattr(self, f"_w_{k}", np.concatenate(v) if v else np.zeros(empty.get(k, (0,))))
    self.num_windows = len(self._w_shard)

  # Pickling: tensorstore handles are per process.
  def __getstate__(self):
    state = dict(self.__dict__)
    state["_handles"] = {}
    return state

  def __setstate__(self, state):
    self.__dict__.update(state)
    self._pid = os.getpid()

  def _array(self, shard: int, sensor: str, kind: str):
    if self._pid != os.getpid():  # forked: handles of the parent must not be reused
      self._handles, self._pid = {}, os.getpid()
    key = (shard, sensor, kind)
    if key not in self._handles:
      path = self.path / "shards" / self.shard_names[shard] / "streams" / sensor / kind
      self._handles[key] = (os.fspath(path), zarr_arrays.open_array(
          path, shape_tail=self.frame_shapes[sensor], dtype=self.dtypes[sensor]))
    return self._handles[key]

  def _check_sensors(self, sensors: Sequence[str]) -> list[int]:
    for s in sensors:
      if s not in self.sensor_specs:
        raise KeyError(f"{self.path / 'manifest.json'}: unknown sensor {s!r}; the dataset has "
                       f"{self.sensor_names}")
    return [self.sensor_names.index(s) for s in sensors]

  def windows(self, split: str, fold: str | None = None,
              sensors: Sequence[str] | None = None) -> np.ndarray:
    """Window ids (int64, ascending) of `split` (and `fold`) whose episode has all `sensors`."""
    if split not in SPLITS:
      raise KeyError(f"unknown split {split!r}; splits are {SPLITS}")
    keep = self._w_split == SPLITS.index(split)
    if fold is not None:
      if fold not in FOLDS:
        raise KeyError(f"unknown fold {fold!r}; folds are {FOLDS}")
      keep &= self._w_fold == FOLDS.index(fold)
    for j in self._check_sensors(sensors or ()):
      keep &= self._w_first_frame[:, j] >= 0
    return np.flatnonzero(keep).astype(np.int64)

  def frame_rows(self, sensor: str, window_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(shard index, first row in the shard's `sensor` frames) of each window."""
    j = self._check_sensors([sensor])[0]
    ids = np.asarray(window_ids, np.int64).reshape(-1)
    first = self._w_first_frame[ids, j]
    if np.any(first < 0):
      w = int(ids[np.argmax(first < 0)])
      raise KeyError(f"window {w} (episode {self.episode_ids[self._w_episode[w]]!r}) has no "
                     f"sensor {sensor!r}")
    return self._w_shard[ids], first

  def read_stream(self, shard: int, sensor: str) -> np.ndarray:
    """Every frame [rows, *frame_shape] of `sensor` in shard `shard`, in one read."""
    path, store = self._array(int(shard), sensor, "frames")
    try:
      return store.read().result()
    except ValueError as e:
      raise StoreError(f"{path}: cannot read the stream: {e}") from None

  def read_frames(self, sensor: str, window_ids: Sequence[int]) -> np.ndarray:
    """Raw frames [n, T, *frame_shape] of `sensor` for each window; reads run concurrently."""
    shards, firsts = self.frame_rows(sensor, window_ids)
    fpw = self.sensor_specs[sensor].frames_per_window
    out = np.empty((len(shards), fpw) + self.frame_shapes[sensor], self.dtypes[sensor])
    pending = []
    # One ts.Batch lets tensorstore coalesce the reads that hit the same shard file.
    with ts.Batch() as batch:
      for shard, first in zip(shards.tolist(), firsts.tolist()):
        path, store = self._array(shard, sensor, "frames")
        pending.append((path, store, first, store[first:first + fpw].read(batch=batch)))
    for n, (path, store, first, fut) in enumerate(pending):
      try:
        out[n] = fut.result()
      except ValueError as e:
        raise StoreError(f"{path}: cannot read rows [{first}, {first + fpw}) "
                         f"({zarr_arrays.chunk_files_text(path, store, first, first + fpw)}): {e}") from None
    return out

  def reference_keys(self, sensor: str, window_ids: Sequence[int]) -> list[tuple[int, int]]:
    """(shard index, reference row) per window: equal keys mean the same reference frame."""
    j = self._check_sensors([sensor])[0]
    ids = np.asarray(window_ids, np.int64).reshape(-1)
    return list(zip(self._w_shard[ids].tolist(), self._w_reference[ids, j].tolist()))

  def read_references(self, sensor: str, window_ids: Sequence[int]) -> np.ndarray:
    """Non-contact reference frames [n, *frame_shape] of `sensor` for each window."""
    j = self._check_sensors([sensor])[0]
    ids = np.asarray(window_ids, np.int64).reshape(-1)
    out = np.empty((len(ids),) + self.frame_shapes[sensor], self.dtypes[sensor])
    pending = []
    with ts.Batch() as batch:
      for w in ids:
        row = int(self._w_reference[w, j])
        if row < 0:
          raise KeyError(f"window {w} has no sensor {sensor!r}")
        path, store = self._array(int(self._w_shard[w]), sensor, "reference")
        pending.append((path, store, row, store[row].read(batch=batch)))
    for n, (path, store, row, fut) in enumerate(pending):
      try:
        out[n] = fut.result()
      except ValueError as e:
        raise StoreError(f"{path}: cannot read row {row} (shard file "
                         f"{zarr_arrays.chunk_file(path, store, row)}): {e}") from None
    return out

  def labels(self, window_ids: Sequence[int], label_sensor: str) -> dict[str, np.ndarray]:
    """object_id [n] int32, wrench [n, 6] float32, slip [n] int8 at `label_sensor`'s last frame."""
    j = self._check_sensors([label_sensor])[0]
    ids = np.asarray(window_ids, np.int64).reshape(-1)
    return {"object_id": self._w_object_id[ids].astype(np.int32),
            "wrench": self._w_wrench[ids, j].astype(np.float32),
            "slip": self._w_slip[ids, j].astype(np.int8)}

  def window_sensors(self, window_id: int) -> tuple[str, ...]:
    return tuple(s for j, s in enumerate(self.sensor_names) if self._w_first_frame[window_id, j] >= 0)

  def read_window(self, window_id: int, sensors: Sequence[str] | None = None,
                  label_sensor: str | None = None) -> Window:
    """One window: raw frames and references of `sensors` (default: all the episode has) and
    labels taken at `label_sensor`'s last frame time (default: the first of `sensors`)."""
    w = int(window_id)
    if not 0 <= w < self.num_windows:
      raise IndexError(f"window {w} out of range [0, {self.num_windows})")
    sensors = tuple(sensors) if sensors else self.window_sensors(w)
    labels = self.labels([w], label_sensor or sensors[0])
    return Window(
        frames={s: self.read_frames(s, [w])[0] for s in sensors},
        reference={s: self.read_references(s, [w])[0] for s in sensors},
        object_id=int(labels["object_id"][0]), wrench=labels["wrench"][0],
        slip=int(labels["slip"][0]), episode_id=self.episode_ids[self._w_episode[w]],
        split=SPLITS[self._w_split[w]], fold=FOLDS[self._w_fold[w]],
        start_time=float(self._w_start_time[w]))


def read_manifest(dataset_dir) -> dict:
  """The parsed manifest.json; StoreError naming the path if missing, not JSON or not HPT."""
  path = Path(dataset_dir) / "manifest.json"
  if not path.exists():
    raise StoreError(f"{path}: missing manifest.json: not a finalized HPT dataset (run "
                     f"finalize_dataset after writing the shards)")
  manifest = _read_json(path, "manifest")
  if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
    raise StoreError(f"{path}: not an HPT manifest (format key is not {FORMAT!r})")
  if manifest.get("schema_version") != SCHEMA_VERSION:
    raise StoreError(f"{path}: schema_version {manifest.get('schema_version')!r}, this code reads "
                     f"{SCHEMA_VERSION}")
  return manifest


def open_dataset(dataset_dir) -> HPTDataset:
  """Opens a finalized dataset; raises StoreError naming the file when something is wrong."""
  return HPTDataset(dataset_dir, read_manifest(dataset_dir))
