"""A downstream task's windows in memory: model-ready inputs and labels of the train, validation and
test folds.

The windows come through the Grain pipeline (`data_pipelines.pipeline.task_dataset`, one ordered
pass per fold), so a probe sees exactly what pretraining saw. The pipeline normalises with the
store's statistics; a backbone carries the statistics of the data it was pretrained on, and
when the two differ (a backbone probed on another store, an adapted sensor) the inputs are
mapped onto the backbone's: x_bb = (x_store * std_store + mean_store - mean_bb) / std_bb.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from experiments.evaluation.probe.heads import TASKS, Task

SLIP_CLASS_NAMES = ("static", "incipient", "slide")
FORCE_AXES = ("fx", "fy", "fz")


@dataclasses.dataclass
class Fold:
  """x: float32 [n, *window] model-ready; y: int [n] (classes) or float32 [n, 3] (N); ids [n]."""

  x: np.ndarray
  y: np.ndarray
  window_ids: np.ndarray

  def __len__(self) -> int:
    return len(self.y)


@dataclasses.dataclass
class TaskData:
  sensor: str
  task: Task
  train: Fold
  test: Fold
  class_names: tuple[str, ...]  # () for force
  data_dir: str
  norm_stats: tuple[np.ndarray, np.ndarray]  # (mean [C], std [C]) the inputs are normalised with
  val: Fold | None = None  # selects probe hyper-parameters; None when the split has no such fold


def class_names(manifest: dict, task: str, labels: np.ndarray) -> tuple[str, ...]:
  if task == "slip":
    return tuple(manifest.get("vocab", {}).get("slip_classes", SLIP_CLASS_NAMES))
  if task == "force":
    return ()
  names = manifest.get("provenance", {}).get("classification_objects")
  if names:
    return tuple(names)
  return tuple(f"object {k}" for k in range(int(labels.max()) + 1))


def renormalize(x: np.ndarray, source, target) -> np.ndarray:
  """Maps inputs normalised with `source` (mean, std) onto `target`'s, per channel (last axis)."""
  (m0, s0), (m1, s1) = source, target
  if np.array_equal(m0, m1) and np.array_equal(s0, s1):
    return x
  scale = (np.asarray(s0, np.float32) / np.asarray(s1, np.float32)).astype(np.float32)
  shift = ((np.asarray(m0, np.float32) - np.asarray(m1, np.float32)) / np.asarray(s1, np.float32))
  return (x * scale + shift.astype(np.float32)).astype(np.float32)


def _labels(task: str, batch: dict) -> np.ndarray:
  if task == "classification":
    return batch["object_id"].astype(np.int32)
  if task == "force":
    return batch["wrench"][:, :3].astype(np.float32)
  return batch["slip"].astype(np.int32)


def _check_labels(task: str, y: np.ndarray, ids: np.ndarray, where: str) -> None:
  bad = ~np.all(np.isfinite(y), axis=1) if task == "force" else y < 0
  if np.any(bad):
    raise ValueError(f"{where}: {int(bad.sum())} of {len(y)} windows have no {task} label "
                     f"(first window ids {ids[bad][:5].tolist()})")


def read_fold(data_dir, task: str, sensor: str, fold: str, *, image_size: int | None,
              norm_stats=None, batch_size: int = 64, max_windows: int | None = None) -> Fold:
  """All windows of split `task`, fold `fold`, sensor `sensor`, in window-id order."""
  from data_pipelines import pipeline
  from data_pipelines.store import hpt_store

  if task not in TASKS:
    raise ValueError(f"unknown task {task!r}; tasks are {TASKS}")
  store = hpt_store.open_dataset(data_dir)
  ds = pipeline.task_dataset(data_dir, split=task, fold=fold, sensor=sensor, batch_size=batch_size,
                             image_size=image_size, seed=0, shuffle=False, repeat=False,
                             drop_remainder=False)
  xs, ys, ids = [], [], []
  seen = 0
  for batch in ds:
    xs.append(batch["x"])
    ys.append(_labels(task, batch))
    ids.append(batch["window_id"])
    seen += len(batch["window_id"])
    if max_windows is not None and seen >= max_windows:
      break
  x, y, w = np.concatenate(xs), np.concatenate(ys), np.concatenate(ids)
  if max_windows is not None:
    x, y, w = x[:max_windows], y[:max_windows], w[:max_windows]
  _check_labels(task, y, w, f"{store.path} split {task!r} fold {fold!r} sensor {sensor!r}")
  if norm_stats is not None:
    x = renormalize(x, store.norm_stats[sensor], norm_stats)
  return Fold(x=x, y=y, window_ids=w.astype(np.int64))


def load_task(data_dir, task: str, sensor: str, *, image_size: int | None, norm_stats=None,
              train_fold: str = "train", test_fold: str = "test", val_fold: str | None = "val",
              batch_size: int = 64, max_train: int | None = None,
              max_test: int | None = None) -> TaskData:
  """Train, test and (when the split has it) validation folds of one task for one sensor.

  Args:
    data_dir: an HPT store with the split `task`.
    task: "classification" | "force" | "slip".
    sensor: whose windows to read.
    image_size: the model's optical input side (None: the stored size).
    norm_stats: (mean [C], std [C]) to normalise with (a backbone's); None: the store's.
    train_fold, test_fold: which folds train the head and which report the metrics.
    val_fold: the fold that selects hyper-parameters (None, or absent from the split: no `val`).
    max_train, max_test: optional caps on the windows read (the first ones in id order; the
      validation fold is capped like the test fold).
  """
  from data_pipelines.store import hpt_store

  store = hpt_store.open_dataset(data_dir)
  if sensor not in store.sensor_specs:
    raise KeyError(f"{store.path / 'manifest.json'}: no sensor {sensor!r}; the store has "
                   f"{store.sensor_names}")
  kw = dict(image_size=image_size, norm_stats=norm_stats, batch_size=batch_size)
  train = read_fold(data_dir, task, sensor, train_fold, max_windows=max_train, **kw)
  test = read_fold(data_dir, task, sensor, test_fold, max_windows=max_test, **kw)
  folds = store.manifest.get("splits", {}).get(task, {}).get("folds", {})
  val = (read_fold(data_dir, task, sensor, val_fold, max_windows=max_test, **kw)
         if val_fold is not None and folds.get(val_fold, {}).get("windows") else None)
  names = class_names(store.manifest, task, np.concatenate([train.y, test.y]))
  if task == "force":
    out_dim = 3
  else:
    out_dim = len(names)
    top = int(max(train.y.max(), test.y.max()))
    if top >= out_dim:
      raise ValueError(f"{store.path}: {task} label {top} but only {out_dim} class names {names}")
  stats = norm_stats if norm_stats is not None else store.norm_stats[sensor]
  return TaskData(sensor=sensor, task=Task(task, out_dim), train=train, test=test,
                  class_names=names, data_dir=str(store.path), norm_stats=stats, val=val)
