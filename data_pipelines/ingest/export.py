"""Writing Episodes out as raw recordings plus a recording spec: the inverse of `ingest`.

What a real rig would leave on disk: an MP4 video (or a PNG folder) per optical sensor with a
timestamps CSV, a CSV (or NPZ) log per taxel sensor and for the F/T sensor, every source on its
own clock (a per-sensor offset) with its timestamps jittered around the nominal ones, and a
spec that ingests it all. Used by the round-trip tests (simulator -> raw files -> ingest -> same
windows) and handy for trying a pipeline on raw data before a rig exists.

Values are written so they read back exactly: taxel and wrench values as 9 significant digits
(every float32 round-trips), times with nanosecond resolution. Video is lossy (MPEG-4 Part 2).
"""

from __future__ import annotations

import pathlib
from typing import Sequence

import cv2
import numpy as np
import yaml

from data_pipelines.store.episode import Episode
from htt_jax import sensors


def _jitter(times: np.ndarray, rng: np.random.Generator, fraction: float) -> np.ndarray:
  """times + uniform noise of +-fraction of the local sample interval (order preserved)."""
  if len(times) < 2 or fraction <= 0:
    return times.copy()
  period = float(np.median(np.diff(times)))
  return times + rng.uniform(-fraction, fraction, len(times)) * period


def _write_times_csv(path: pathlib.Path, times: np.ndarray):
  np.savetxt(path, times, fmt="%.9f", header="t", comments="")


def _write_video(path: pathlib.Path, frames: np.ndarray, fps: float):
  h, w = frames.shape[1:3]
  writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
  if not writer.isOpened():
    raise RuntimeError(f"{path}: OpenCV cannot write MPEG-4 video")
  for frame in frames:
    writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
  writer.release()


def _write_log_csv(path: pathlib.Path, times: np.ndarray, values: np.ndarray, names: list[str],
                   extra: dict[str, np.ndarray] | None = None):
  extra = extra or {}
  columns = [times[:, None]] + [values.astype(np.float64)] + [v[:, None].astype(np.float64) for v in extra.values()]
  fmt = ["%.9f"] + ["%.9g"] * values.shape[1] + ["%d"] * len(extra)
  np.savetxt(path, np.concatenate(columns, axis=1), fmt=fmt, delimiter=",",
             header=",".join(["t"] + names + list(extra)), comments="")


def export_recording(episodes: Sequence[Episode], out_dir, *, name: str = "exported", seed: int = 0,
                     jitter: float = 0.2, clock_offsets_s: dict[str, float] | None = None,
                     optical: str = "video", taxel: str = "csv", slip: str = "derive") -> pathlib.Path:
  """Writes `episodes` as raw recordings under `out_dir` and returns the spec's path.

  Args:
    episodes: the episodes (any sensors, optional wrench).
    out_dir: folder to write (created).
    name: the spec's name (becomes the shard name on ingest).
    seed: seeds the timestamp jitter.
    jitter: timestamps move uniformly by up to this fraction of the sample interval.
    clock_offsets_s: sensor (or "ft") -> seconds its clock runs ahead of the episode clock;
      default 100 s x (sensor's position + 1), so every source really has its own clock.
    optical: "video" (MP4, lossy) or "images" (PNG folder, lossless).
    taxel: "csv" or "npz".
    slip: "derive" (labels recomputed from the wrench on ingest), "column" (written into the F/T
      CSV) or "none".

  Windows are listed explicitly (window_starts_s) so the ingested windows are the episodes' own.
  """
  out = pathlib.Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  rng = np.random.default_rng(seed)
  spec_episodes = []
  for i, ep in enumerate(episodes):
    folder = out / f"ep{i:04d}"
    folder.mkdir(exist_ok=True)
    offsets = dict(clock_offsets_s or {})
    sources = {}
    for j, s in enumerate(ep.sensors):
      spec = sensors.get(s)
      offset = offsets.get(s, 100.0 * (j + 1))
      times = _jitter(np.asarray(ep.timestamps[s], np.float64), rng, jitter) + offset
      frames = np.asarray(ep.frames[s])
      if spec.is_optical:
        ref_path = folder / f"{s}_reference.png"
        cv2.imwrite(str(ref_path), cv2.cvtColor(np.asarray(ep.reference[s]), cv2.COLOR_RGB2BGR))
        _write_times_csv(folder / f"{s}_timestamps.csv", times)
        if optical == "video":
          _write_video(folder / f"{s}.mp4", frames, spec.rate_hz)
          source = {"video": f"{folder.name}/{s}.mp4"}
        else:
          (folder / s).mkdir(exist_ok=True)
          for k, frame in enumerate(frames):
            cv2.imwrite(str(folder / s / f"frame_{k}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
          source = {"images": f"{folder.name}/{s}"}
        source["timestamps"] = f"{folder.name}/{s}_timestamps.csv"
      else:
        ref_path = folder / f"{s}_reference.npy"
        np.save(ref_path, np.asarray(ep.reference[s], np.float32))
        names = [f"c{c}" for c in range(spec.channels)]
        if taxel == "csv":
          _write_log_csv(folder / f"{s}.csv", times, frames, names)
          source = {"csv": f"{folder.name}/{s}.csv", "time_column": "t"}
        else:
          np.savez(folder / f"{s}.npz", t=times, values=frames.astype(np.float32))
          source = {"npz": f"{folder.name}/{s}.npz"}
      source["time_offset_s"] = -offset
      source["reference"] = {"file": f"{folder.name}/{ref_path.name}"}
      sources[s] = source
    entry = {"id": ep.episode_id, "split": ep.split, "fold": ep.fold, "object_id": int(ep.object_id),
             "object_name": ep.object_name, "motion": ep.motion, "sensors": sources,
             "window_starts_s": [float(x) for x in np.asarray(ep.window_starts)]}
    if ep.wrench is not None:
      offset = offsets.get("ft", 50.0)
      wts = np.asarray(ep.wrench_timestamps, np.float64)
      extra = {"slip": np.asarray(ep.slip)} if slip == "column" and ep.slip is not None else None
      _write_log_csv(folder / "ft.csv", _jitter(wts, rng, jitter) + offset, np.asarray(ep.wrench),
                     ["fx", "fy", "fz", "tx", "ty", "tz"], extra)
      ft = {"csv": f"{folder.name}/ft.csv", "time_column": "t", "columns": ["fx", "fy", "fz", "tx", "ty", "tz"],
            "time_offset_s": -offset}
      if len(wts) > 1:  # de-jitter onto the logged rate, as for the tactile sensors
        rate = float(1.0 / np.median(np.diff(wts)))
        ft["rate_hz"] = float(round(rate)) if abs(rate - round(rate)) < 1e-6 * rate else rate
      if extra:
        ft["slip_column"] = "slip"
      entry["ft"] = ft
      entry["slip"] = slip if ep.slip is not None or slip == "derive" else "none"
    spec_episodes.append(entry)
  spec_path = out / "recording.yaml"
  spec_path.write_text(yaml.safe_dump({"name": name, "episodes": spec_episodes}, sort_keys=False))
  return spec_path
