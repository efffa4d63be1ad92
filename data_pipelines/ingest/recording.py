"""Ingest real sensor recordings into the HPT store.

    python -m data_pipelines.ingest --spec recording.yaml --out DIR [--sensor-file my_sensor.py]

For every episode of the spec (see `data_pipelines.ingest.spec` and examples/recording.yaml):
read each sensor's raw recording (video / image folder for optical sensors, CSV / NPY / NPZ log for
taxel sensors, each with its own clock), select its samples onto the sensor's nominal grid
(nearest sample per tick, never interpolated: `ingest_timeline`), cut the 0.2 s windows in which
all sensors align (the others are dropped and counted), pick each sensor's non-contact reference
frame, read the F/T log and derive slip labels with the shared labeller when asked, and write the
episodes as one shard through `hpt_store.write_shard`; `finalize_dataset` then writes the manifest
with the normalisation statistics (per-channel mean/std of reference-subtracted frames, computed by
the store from the shard sums) and every sensor's SensorSpec, so sensors registered only for this
recording travel with the data.

Nothing is written for a failed ingestion: a new dataset is built in a hidden sibling folder and
renamed to DIR only when complete; `--append` adds one shard to an existing dataset atomically
(the store's writer) and removes it again if the manifest cannot be rewritten.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import os
import pathlib
import re
import shutil
import sys

import cv2
import numpy as np
import tqdm

from data_pipelines import slip_labels
from data_pipelines.ingest import logs as ingest_logs
from data_pipelines.ingest import spec as recording_spec
from data_pipelines.ingest import timeline as ingest_timeline
from data_pipelines.ingest import video as ingest_video
from data_pipelines.ingest.logs import RecordingError
from data_pipelines.store import episode as episode_lib
from data_pipelines.store import hpt_store, temp_siblings
from htt_jax import sensors


@dataclasses.dataclass(frozen=True)
class EpisodeReport:
  """What ingestion did with one episode.

  Attributes:
    episode_id: the episode.
    grid_origin_s: sensor -> its grid origin (s, episode clock): tick k at origin + k / rate.
    windows: windows kept.
    candidates: windows that fit in the time all sensors overlap.
    outside: listed window starts (window_starts_s) with no whole window in the recording.
    dropped_by_sensor: sensor -> candidate windows dropped because that sensor had a gap.
    gaps: sensor -> nominal ticks with no sample within tolerance.
    max_offset_s: sensor -> largest |sample time - nominal tick| of the selected samples.
    recorded: sensor -> samples in the recording.
    master: the sensor windows start on (the slowest).
  """

  episode_id: str
  grid_origin_s: dict[str, float]
  windows: int
  candidates: int
  dropped_by_sensor: dict[str, int]
  gaps: dict[str, int]
  max_offset_s: dict[str, float]
  recorded: dict[str, int]
  master: str
  outside: int = 0

  @property
  def dropped(self) -> int:
    return self.candidates - self.windows


def _reference(frames: np.ndarray, times: np.ndarray, ref: recording_spec.Reference, rate_hz: float,
               src: recording_spec.Source) -> np.ndarray:
  """The non-contact frame [*frame_shape] (dtype of frames) picked as the spec says."""
  if ref.first_frames is not None:
    if ref.first_frames > len(frames):
      raise RecordingError(f"{src.where}: reference first_frames={ref.first_frames}, but only "
                           f"{len(frames)} frames were selected from {src.path}")
    mean = frames[:ref.first_frames].astype(np.float64).mean(axis=0)
    return np.rint(mean).astype(np.uint8) if frames.dtype == np.uint8 else mean.astype(frames.dtype)
  if ref.frame is not None:
    if not 0 <= ref.frame < len(frames):
      raise RecordingError(f"{src.where}: reference frame {ref.frame} is out of range: {len(frames)} "
                           f"frames were selected from {src.path}")
    return frames[ref.frame].copy()
  if ref.file is not None:
    return _reference_file(ref.file, frames, src)
  k = int(np.argmin(np.abs(times - ref.time_s)))
  if abs(times[k] - ref.time_s) > 1.0 / rate_hz:
    raise RecordingError(f"{src.where}: reference time_s={ref.time_s:g} s has no frame within one "
                         f"period (nearest at {times[k]:.4f} s) in {src.path}")
  return frames[k].copy()


def _reference_file(path: pathlib.Path, frames: np.ndarray, src: recording_spec.Source) -> np.ndarray:
  """A separately captured non-contact frame, checked against the stream's frame shape."""
  if not path.is_file():
    raise RecordingError(f"{src.where}: {path}: no such reference file")
  if path.suffix == ".npy":
    ref = np.load(path, allow_pickle=False)
  elif frames.dtype == np.uint8:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
      raise RecordingError(f"{src.where}: {path}: cannot decode reference image")
    ref = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
  else:
    try:
      ref = np.loadtxt(path, delimiter="," if "," in path.read_text() else None, ndmin=1)
    except ValueError as e:
      raise RecordingError(f"{src.where}: {path}: reference is not a line of numbers: {e}") from None
  if ref.shape != frames.shape[1:]:
    raise RecordingError(f"{src.where}: {path}: reference has shape {ref.shape}, the frames of "
                         f"{src.path} have {frames.shape[1:]}")
  if not np.isfinite(ref).all():
    raise RecordingError(f"{src.where}: {path}: reference has NaN or infinite values")
  return ref.astype(frames.dtype)


def _read_sensor(src: recording_spec.Source) -> tuple[np.ndarray, np.ndarray]:
  """(frames [N, *shape] uint8 RGB or float32 [N, C], times [N] s) of one source, as recorded."""
  spec = sensors.get(src.sensor)
  if spec.is_optical:
    return ingest_video.read_optical(src)
  times, values, _ = ingest_logs.read_log(src, spec.channels)
  return values.astype(np.float32), times


def _read_ft(ep: recording_spec.EpisodeSpec, params: slip_labels.SlipLabelParams):
  """(wrench [T_w, 6] float32, timestamps [T_w] s, slip [T_w] int8 or None) of the F/T log."""
  src = ep.ft
  times, values, extra = ingest_logs.read_log(src, 6)
  rows = np.arange(len(times))
  if src.rate_hz is not None:
    sel = ingest_timeline.select_nominal(times, src.rate_hz, src.grid_origin_s, src.tolerance_s, src.where,
                                         src.path)
    rows, times = sel.samples, sel.times
  wrench = values[rows].astype(np.float32)
  slip = None
  if ep.slip == "derive":
    slip = slip_labels.label_slip(wrench, params, where=f"{src.where}: {src.path}")
  elif ep.slip == "column":
    given = extra[src.slip_column][rows]
    valid = np.isin(given, np.arange(-1, len(episode_lib.SLIP_CLASSES)))
    if not valid.all():
      raise RecordingError(f"{src.where}: {src.path}: column {src.slip_column!r} must hold slip classes "
                           f"-1..{len(episode_lib.SLIP_CLASSES) - 1}, got {given[~valid][0]!r}")
    slip = given.astype(np.int8)
  return wrench, times, slip


def load_episode(ep: recording_spec.EpisodeSpec,
                 params: slip_labels.SlipLabelParams | None = None) -> tuple[episode_lib.Episode, EpisodeReport]:
  """Reads, selects, aligns and labels one episode of a spec.

  Returns:
    (the Episode for `hpt_store.write_shard`, what was kept and dropped).

  Raises:
    RecordingError / SpecError naming the file, the episode and the problem.
  """
  raw = {s: _read_sensor(src) for s, src in ep.sources.items()}
  rates = {s: sensors.get(s).rate_hz for s in ep.sources}
  streams = {s: ingest_timeline.select_nominal(raw[s][1], rates[s], src.grid_origin_s, src.tolerance_s,
                                               src.where, src.path)
             for s, src in ep.sources.items()}
  cut = ingest_timeline.cut_windows(streams, ep.window_stride_s, ep.window_offset_s, ep.where,
                                    starts_s=ep.window_starts_s)
  if not len(cut.starts):
    detail = ", ".join(f"{s}: {streams[s].gaps} of {streams[s].last_tick - streams[s].first_tick + 1} "
                       f"ticks without a sample within tolerance" for s in streams)
    raise RecordingError(f"{ep.where}: no window aligns: all {cut.candidates} candidate windows have "
                         f"gaps ({detail}); check tolerance_s and the sources' clocks")
  frames, timestamps, reference = {}, {}, {}
  for s, src in ep.sources.items():
    frames[s] = raw[s][0][streams[s].samples]
    timestamps[s] = streams[s].times
    reference[s] = _reference(frames[s], timestamps[s], src.reference, rates[s], src)
  wrench = wrench_ts = slip = None
  if ep.ft is not None:
    wrench, wrench_ts, slip = _read_ft(ep, params or slip_labels.SlipLabelParams())
  episode = episode_lib.Episode(
      episode_id=ep.episode_id, split=ep.split, fold=ep.fold, sensors=ep.sensors, frames=frames,
      timestamps=timestamps, reference=reference, window_starts=cut.starts, object_id=ep.object_id,
      object_name=ep.object_name, motion=ep.motion, wrench=wrench, wrench_timestamps=wrench_ts, slip=slip)
  report = EpisodeReport(
      episode_id=ep.episode_id, grid_origin_s={s: streams[s].origin_s for s in streams},
      windows=len(cut.starts), candidates=cut.candidates,
      dropped_by_sensor=cut.dropped_by_sensor, gaps={s: streams[s].gaps for s in streams},
      max_offset_s={s: streams[s].max_offset_s for s in streams},
      recorded={s: len(raw[s][1]) for s in raw}, master=cut.master, outside=cut.outside)
  return episode, report


def _shard_name(name: str) -> str:
  cleaned = re.sub(r"[^A-Za-z0-9_.\-]+", "_", name).strip("._-")
  return cleaned or "recording"


def _sha256(path: pathlib.Path) -> str:
  return hashlib.sha256(path.read_bytes()).hexdigest()


def ingest(spec_path, out_dir, *, sensor_files=(), append: bool = False, shard: str | None = None,
           progress: bool = True) -> dict:
  """Ingests every episode of a recording spec into the dataset at `out_dir`.

  Args:
    spec_path: the recording spec (YAML).
    out_dir: the dataset directory: must not exist (or be empty) unless `append`.
    sensor_files: extra Python files that register sensors (`--sensor-file`).
    append: add this recording as a new shard of the existing dataset at `out_dir`.
    shard: shard name (default: the spec's name).
    progress: show a progress bar on stderr.

  Returns:
    A summary: out, shard, episodes, windows, windows_dropped, dropped_by_sensor, per-episode
    reports, norm_stats (from the manifest) and the sensors the spec registered.

  Raises:
    SpecError, RecordingError naming the file, episode and problem; FileExistsError if `out_dir`
    holds data and `append` is False.
  """
  spec = recording_spec.load(spec_path, sensor_files=tuple(sensor_files))
  out = pathlib.Path(out_dir).resolve()
  shard = shard or _shard_name(spec.name)
  existing_manifest = None
  if append:
    existing_manifest = hpt_store.read_manifest(out)
    target = out
  else:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
      raise FileExistsError(f"{out}: already exists and is not empty (use --append to add a shard)")
    target = temp_siblings.new(out.parent, f".{out.name}.ingest-")
  reports: list[EpisodeReport] = []
  shapes: dict[str, tuple[tuple[int, ...], str]] = {}
  bar = tqdm.tqdm(spec.episodes, desc=f"ingest {spec.name}", unit="episode", disable=not progress,
                  file=sys.stderr)

  def episodes():
    kept = dropped = 0
    for ep in bar:
      episode, report = load_episode(ep, spec.slip_params)
      for s in episode.sensors:
        shape = tuple(episode.frames[s].shape[1:])
        first = shapes.setdefault(s, (shape, ep.episode_id))
        if first[0] != shape:
          raise RecordingError(f"{ep.sources[s].where}: {ep.sources[s].path}: frames are {shape}, but "
                               f"episode {first[1]!r} recorded {s!r} at {first[0]}; one dataset holds "
                               f"one frame size per sensor")
      reports.append(report)
      kept, dropped = kept + report.windows, dropped + report.dropped
      bar.set_postfix(windows=kept, dropped=dropped)
      yield episode

  wrote_shard = False
  try:
    hpt_store.write_shard(target, shard, episodes())
    wrote_shard = True
    pairs = [list(p) for p in spec.pairs]
    provenance = {"source": "data_pipelines.ingest", "recordings": []}
    if existing_manifest is not None:
      provenance = dict(existing_manifest.get("provenance") or {})
      provenance.setdefault("recordings", [])
      pairs = [list(p) for p in existing_manifest.get("pairs", [])] + [p for p in pairs if p not in
                                                                      existing_manifest.get("pairs", [])]
    provenance["recordings"] = list(provenance.get("recordings", [])) + [{
        "shard": shard, "spec": str(spec.path), "spec_sha256": _sha256(spec.path), "name": spec.name,
        "episodes": len(reports), "windows": sum(r.windows for r in reports),
        "windows_dropped": sum(r.dropped for r in reports),
        "ingested": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **({"provenance": spec.provenance} if spec.provenance else {})}]
    manifest = hpt_store.finalize_dataset(target, pairs=pairs, provenance=provenance)
    if not append:
      if out.exists():
        out.rmdir()  # empty (checked above)
      os.rename(target, out)
  except BaseException:
    if not append:
      shutil.rmtree(target, ignore_errors=True)
    elif wrote_shard:
      shutil.rmtree(out / "shards" / shard, ignore_errors=True)
    raise
  finally:
    bar.close()
  dropped_by = {}
  for r in reports:
    for s, n in r.dropped_by_sensor.items():
      dropped_by[s] = dropped_by.get(s, 0) + n
  return {
      "out": str(out), "shard": shard, "episodes": len(reports),
      "windows": sum(r.windows for r in reports), "windows_dropped": sum(r.dropped for r in reports),
      "dropped_by_sensor": dropped_by, "registered_sensors": list(spec.registered),
      "norm_stats": manifest["norm_stats"],
      "per_episode": [dataclasses.asdict(r) for r in reports],
  }
