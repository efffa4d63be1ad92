"""HPT-sim: generates a whole HPT dataset (all four splits) into the store, in parallel.

`generate(out_dir, preset, seed)` plans every episode (which object, sensors, motion, fold and
seed), groups them into shards, and has a 'spawn' process pool simulate the shards; each worker
writes its own shards with `hpt_store.write_shard`, the parent calls `finalize_dataset`. The plan
and every episode's random stream depend only on (preset, seed), never on the worker count or
the order shards finish in, so the same seed gives identical arrays.

Presets (`PRESETS`): `tiny` (tests: seconds, yet every split, sensor and class), `small` (the
CPU main job's default: minutes on 2 cores), `large` (sized for a GPU pretraining run).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import shutil
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from data_pipelines.sim import objects as sim_objects
from data_pipelines.sim.motions import MOTIONS
from data_pipelines.store.episode import SPLITS
from htt_jax import sensors as sensor_registry

SIM_VERSION = "hpt-sim-1"
RIG_SENSORS = ("xela", "tac02", "dtact9", "gsmini", "gelsight")
_SPLIT_CODE = {"pretrain": 1, "classification": 2, "force": 3, "slip": 4, "single": 5}


@dataclasses.dataclass(frozen=True)
class Preset:
  """How much data a preset makes.

  Attributes:
    name: preset name.
    optical_shape: (H, W) stored optical frame size (Taxim renders at this resolution).
    pretrain_episodes_per_pair: paired UMI grasps of random objects, per sensor pair.
    pretrain_seconds: their duration.
    gelsight_pretrain_episodes: unlabelled single-sensor `gelsight` grasps (pretrain split).
    classification_episodes: per object and per pair.
    classification_seconds: their duration.
    rig_episodes_per_probe: force-rig and slip-rig episodes per probe, sensor and split.
    rig_seconds: rig episode duration (paper: 4 s).
    window_stride_s: spacing of window starts (windows overlap when < 0.2 s).
    random_objects: size of the pretraining object pool.
    episodes_per_shard: shard size.
  """

  name: str
  optical_shape: tuple[int, int]
  pretrain_episodes_per_pair: int
  pretrain_seconds: float
  gelsight_pretrain_episodes: int
  classification_episodes: int
  classification_seconds: float
  rig_episodes_per_probe: int
  rig_seconds: float
  window_stride_s: float
  random_objects: int
  episodes_per_shard: int


PRESETS = {p.name: p for p in (
    Preset("tiny", (24, 32), pretrain_episodes_per_pair=4, pretrain_seconds=1.0,
           gelsight_pretrain_episodes=2, classification_episodes=2, classification_seconds=1.0,
           rig_episodes_per_probe=1, rig_seconds=4.0, window_stride_s=0.1, random_objects=8,
           episodes_per_shard=24),
    # 72 x 96: Taxim costs ~2x less than at 96 x 128 and the model's input is 64 x 64 (BUILD_NOTES).
    Preset("small", (72, 96), pretrain_episodes_per_pair=240, pretrain_seconds=3.0,
           gelsight_pretrain_episodes=30, classification_episodes=8, classification_seconds=2.0,
           rig_episodes_per_probe=6, rig_seconds=4.0, window_stride_s=0.1, random_objects=400,
           episodes_per_shard=40),
    # Registry resolution; ~38k pretraining windows per pair at 0.05 s stride and ~30 GB of frames
    # (camera noise keeps optical frames nearly incompressible); made by a many-core host.
    Preset("large", (240, 320), pretrain_episodes_per_pair=500, pretrain_seconds=4.0,
           gelsight_pretrain_episodes=100, classification_episodes=12, classification_seconds=3.0,
           rig_episodes_per_probe=12, rig_seconds=4.0, window_stride_s=0.05, random_objects=2000,
           episodes_per_shard=20),
)}


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
  """Everything a worker needs to simulate one episode (small and picklable).

  kind: "pair" | "single" | "rig"; obj: ("class", i) | ("random", j) | ("probe", k).
  """

  kind: str
  episode_id: str
  split: str
  fold: str
  sensors: tuple[str, ...]
  obj: tuple[str, int]
  motion: str
  duration: float
  seed: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class ShardJob:
  name: str
  specs: tuple[EpisodeSpec, ...]
  preset: Preset
  seed: int


def assign_folds(n: int, rng: np.random.Generator) -> list[str]:
  """Folds of n episodes of one group: 20 % test, 20 % val (when n >= 5), the rest train."""
  n_test = max(1, int(round(0.2 * n))) if n >= 2 else 0
  n_val = int(round(0.2 * n)) if n >= 5 else 0
  folds = ["test"] * n_test + ["val"] * n_val + ["train"] * (n - n_test - n_val)
  return [folds[i] for i in rng.permutation(n)]


def plan(preset: Preset, seed: int, splits: Sequence[str] | None = None) -> list[EpisodeSpec]:
  """Every episode of the dataset, in a fixed order (see module docstring).

  `splits` keeps only those splits' episodes (each episode is the same as in the full plan).
  """
  rng = np.random.default_rng([seed, 0])
  specs: list[EpisodeSpec] = []
  motions = MOTIONS
  counts: dict[str, int] = {}

  def add(kind, split, fold, sensors, obj, motion, duration):
    index = counts[split] = counts.get(split, -1) + 1
    specs.append(EpisodeSpec(kind, f"{split}/{index:06d}", split, fold, tuple(sensors), obj, motion,
                             float(duration), (int(seed), _SPLIT_CODE[split], index)))

  for pair in sensor_registry.PAIRS:
    for _ in range(preset.pretrain_episodes_per_pair):
      add("pair", "pretrain", "train", pair, ("random", int(rng.integers(preset.random_objects))),
          str(rng.choice(motions)), preset.pretrain_seconds)
  for _ in range(preset.gelsight_pretrain_episodes):
    add("single", "pretrain", "train", ("gelsight",), ("random", int(rng.integers(preset.random_objects))),
        str(rng.choice(motions)), preset.pretrain_seconds)
  for pair in sensor_registry.PAIRS:
    for obj in sim_objects.CLASSIFICATION_OBJECTS:
      n = preset.classification_episodes
      folds = assign_folds(n, rng)
      offset = int(rng.integers(3))
      for r in range(n):  # motions cycle so every object is pressed, twisted and slid
        add("pair", "classification", folds[r], pair, ("class", obj.object_id), motions[(r + offset) % 3],
            preset.classification_seconds)
  for split in ("force", "slip"):
    for sensor in RIG_SENSORS:
      n = len(sim_objects.PROBES) * preset.rig_episodes_per_probe
      folds = assign_folds(n, rng)  # per sensor, so even one episode per probe has a test fold
      for r in range(n):
        add("rig", split, folds[r], (sensor,), ("probe", r % len(sim_objects.PROBES)),
            "slide" if split == "slip" else "press", preset.rig_seconds)
  if splits is not None:
    unknown = set(splits) - set(SPLITS)
    if unknown:
      raise KeyError(f"unknown splits {sorted(unknown)}; splits are {SPLITS}")
    specs = [s for s in specs if s.split in splits]
  return specs


def shard_jobs(preset: Preset, seed: int, splits: Sequence[str] | None = None) -> list[ShardJob]:
  """The plan cut into shards: consecutive episodes of one split, `episodes_per_shard` each."""
  specs = plan(preset, seed, splits)
  jobs = []
  for split in ("pretrain", "classification", "force", "slip"):
    mine = [s for s in specs if s.split == split]
    for k in range(0, len(mine), preset.episodes_per_shard):
      jobs.append(ShardJob(f"{split}-{k // preset.episodes_per_shard:04d}",
                           tuple(mine[k:k + preset.episodes_per_shard]), preset, seed))
  return jobs


def resolve_object(ref: tuple[str, int], seed: int) -> sim_objects.TactileObject:
  kind, i = ref
  if kind == "class":
    return sim_objects.CLASSIFICATION_OBJECTS[i]
  if kind == "probe":
    return sim_objects.PROBES[i]
  if kind == "random":
    return sim_objects.random_object(np.random.default_rng([seed, 99, i]), i)
  raise ValueError(f"unknown object reference {ref!r}")


def build_episode(spec: EpisodeSpec, preset: Preset, seed: int):
  """Simulates one planned episode; returns the `Episode`."""
  from data_pipelines.sim import episodes as sim_episodes
  obj = resolve_object(spec.obj, seed)
  shape = preset.optical_shape
  if spec.kind == "pair":
    return sim_episodes.pair_episode(spec.episode_id, spec.split, spec.fold, spec.sensors, obj,
                                     spec.motion, spec.duration, preset.window_stride_s, shape, spec.seed)
  if spec.kind == "single":
    return sim_episodes.single_episode(spec.episode_id, spec.sensors[0], obj, spec.motion, spec.duration,
                                       preset.window_stride_s, shape, spec.seed)
  if spec.kind == "rig":
    ep, _ = sim_episodes.rig_episode(spec.episode_id, spec.split, spec.fold, spec.sensors[0], obj,
                                     spec.duration, preset.window_stride_s, shape, spec.seed)
    return ep
  raise ValueError(f"episode {spec.episode_id!r}: unknown kind {spec.kind!r}")


_PROGRESS = None  # the worker's progress queue (set by the pool initializer)


def _init_worker(queue, threads: int) -> None:
  global _PROGRESS
  _PROGRESS = queue
  from data_pipelines.sim import optical as sim_optical
  sim_optical.configure_worker_jax(threads)


def run_shard(job: ShardJob, out_dir: str) -> dict:
  """Simulates and writes one shard; returns its summary plus simulator statistics."""
  from data_pipelines.store import hpt_store
  slip_counts = np.zeros(3, np.int64)

  def episodes():
    for spec in job.specs:
      ep = build_episode(spec, job.preset, job.seed)
      if ep.slip is not None:
        slip_counts[:] += np.bincount(ep.slip.astype(np.int64), minlength=3)[:3]
      yield ep
      if _PROGRESS is not None:
        _PROGRESS.put(1)

  t0 = time.perf_counter()
  summary = hpt_store.write_shard(out_dir, job.name, episodes())
  return {"shard": job.name, "episodes": summary["counts"]["episodes"],
          "windows": summary["counts"]["windows"], "frames": summary["counts"]["frames"],
          "slip_counts": slip_counts.tolist(), "seconds": time.perf_counter() - t0}


def generate(out_dir, preset: str = "small", seed: int = 0, workers: int | None = None,
             progress: bool = True, overwrite: bool = False, splits: Sequence[str] | None = None) -> Path:
  """Simulates a complete HPT dataset into `out_dir` and returns its path.

  The dataset is built in a sibling temp folder and renamed into place when finalized, so
  `out_dir` either does not exist or holds a whole dataset. If another process renames its
  finished dataset into `out_dir` first, that dataset is kept and returned.

  Args:
    out_dir: dataset directory to create.
    preset: "tiny" | "small" | "large".
    seed: random seed; the same seed gives identical arrays.
    workers: processes (default: all cores); 1 runs in this process.
    progress: show a tqdm progress bar.
    overwrite: replace an existing `out_dir`.
    splits: only these splits (for experiments; the default dataset has all four).

  Raises:
    FileExistsError if `out_dir` exists and not `overwrite`; KeyError for an unknown preset.
  """
  from data_pipelines.store import hpt_store, temp_siblings
  if preset not in PRESETS:
    raise KeyError(f"unknown preset {preset!r}; presets: {sorted(PRESETS)}")
  p = PRESETS[preset]
  out = Path(out_dir)
  if out.exists() and not overwrite:
    raise FileExistsError(f"{out}: already exists (pass overwrite=True / --overwrite to replace it)")
  workers = max(1, int(workers or os.cpu_count() or 1))
  jobs = shard_jobs(p, seed, splits)
  # Expensive shards first (optical-heavy), so the pool's tail is short.
  order = sorted(range(len(jobs)), key=lambda i: -_cost(jobs[i]))
  tmp = temp_siblings.new(out.parent, f".{out.name}.tmp-")
  tmp.mkdir(parents=True)
  t0 = time.perf_counter()
  total = sum(len(j.specs) for j in jobs)
  bar = _progress_bar(total, f"HPT-sim {preset}", progress)
  results = []
  try:
    if workers == 1:
      global _PROGRESS
      queue = _CallbackQueue(bar)
      _PROGRESS = queue
      try:
        for i in order:
          results.append(run_shard(jobs[i], str(tmp)))
      finally:
        _PROGRESS = None
    else:
      ctx = multiprocessing.get_context("spawn")
      queue = ctx.Queue()
      threads = 1 if workers >= (os.cpu_count() or 1) else 2
      with ctx.Pool(workers, initializer=_init_worker, initargs=(queue, threads)) as pool:
        pending = [pool.apply_async(run_shard, (jobs[i], str(tmp))) for i in order]
        while pending:
          _drain(queue, bar)
          done = [r for r in pending if r.ready()]
          for r in done:
            results.append(r.get())
            pending.remove(r)
          if pending:
            time.sleep(0.05)
        _drain(queue, bar)
    seconds = time.perf_counter() - t0
    slip = np.sum([r["slip_counts"] for r in results], axis=0)
    provenance = provenance_of(p, seed, workers, seconds, slip)
    if splits is not None:
      provenance["only_splits"] = sorted(splits)
    hpt_store.finalize_dataset(tmp, pairs=sensor_registry.PAIRS, provenance=provenance)
    if out.exists() and overwrite:
      shutil.rmtree(out)
    try:
      os.rename(tmp, out)
    except OSError:
      if not (out / "manifest.json").exists():
        raise
      # Another process finished the same dataset first (two trainers filling one cache).
      shutil.rmtree(tmp, ignore_errors=True)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  finally:
    if bar is not None:
      bar.close()
  return out


def provenance_of(p: Preset, seed: int, workers: int, seconds: float, slip_counts: np.ndarray) -> dict:
  slip_total = max(int(slip_counts.sum()), 1)
  return {
      "generator": SIM_VERSION,
      "preset": dataclasses.asdict(p),
      "seed": int(seed),
      "workers": int(workers),
      "seconds": round(float(seconds), 2),
      "optical_shape": list(p.optical_shape),
      "classification_objects": list(sim_objects.CLASS_NAMES),
      "probes": list(sim_objects.PROBE_NAMES),
      "rig_sensors": list(RIG_SENSORS),
      "slip_class_balance": {c: round(int(n) / slip_total, 4)
                             for c, n in zip(("static", "incipient", "slide"), slip_counts)},
      "conventions": {
          "frame": "x along image columns / taxel cols, y along rows, z = x cross y out of the "
                   "sensing surface; wrench = force of the object on the sensor (pressing: fz < 0)",
          "timestamps": "(k + 0.5) / rate_hz s: mid-exposure, never on a window boundary",
          "reference": "frame 0 of every sensor stream; the object is lifted off the gel then",
      },
  }


def _cost(job: ShardJob) -> float:
  cost = 0.0
  for s in job.specs:
    optical = [x for x in s.sensors if sensor_registry.get(x).is_optical]
    cost += s.duration * (1 + 3 * sum(x in ("gsmini", "gelsight") for x in optical))
  return cost


class _CallbackQueue:
  """Stands in for the worker queue when everything runs in this process."""

  def __init__(self, bar):
    self.bar = bar

  def put(self, n):
    if self.bar is not None:
      self.bar.update(n)


def _drain(queue, bar) -> None:
  while True:
    try:
      n = queue.get_nowait()
    except Exception:  # queue.Empty
      return
    if bar is not None:
      bar.update(n)


def _progress_bar(total: int, desc: str, enabled: bool):
  if not enabled:
    return None
  from tqdm import tqdm
  return tqdm(total=total, desc=desc, unit="ep", smoothing=0.05)
