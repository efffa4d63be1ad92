"""Is HPT-sim learnable but not trivial? Simple numpy baselines on raw features; prints JSON.

  python -m benchmarks.sim_learnability [--data DIR | --preset small] [--seed 0] [--groups]

For every sensor, on the stored windows (reference subtracted, nothing learned upstream):
  * classification (20 objects): softmax regression on pose-invariant raw statistics of the
    window (`experiments.evaluation.raw_features.stored_features`) trained on the train fold,
    top-1 on the test fold; chance is 5 %;
  * force (force rig): ridge regression of (fx, fy, fz) from the same features, test MAE per
    axis against predicting the train mean;
  * slip (slip rig): softmax regression of the slip class, test macro-F1 against always
    predicting the majority class.
With --groups, classification is also scored on each group of statistics alone and on all but
that group (`raw_features.feature_groups`): which kind of statistic carries the object.
The simulator is meant to sit between the two failure modes: a task near chance means the
object signatures are too weak, one near 100 % means the nuisances (pose, depth, contact place,
motion, noise) are too weak.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from data_pipelines.store import hpt_store
from experiments.evaluation.raw_features import feature_groups, stored_features
from htt_jax import sensors as sensor_registry


def _standardise(train: np.ndarray, *others: np.ndarray):
  mu, sd = train.mean(0), train.std(0) + 1e-6
  return [(a - mu) / sd for a in (train, *others)]


def softmax_regression(x: np.ndarray, y: np.ndarray, classes: int, l2: float = 1e-2,
                       steps: int = 400, lr: float = 0.5, balanced: bool = False) -> np.ndarray:
  """Weights [D + 1, K] of multinomial logistic regression (full-batch gradient descent + momentum)."""
  n, d = x.shape
  xb = np.concatenate([x, np.ones((n, 1), np.float32)], 1)
  onehot = np.eye(classes, dtype=np.float32)[y]
  weight = np.ones(n, np.float32)
  if balanced:  # inverse class frequency, so rare classes (incipient slip) are not ignored
    counts = np.bincount(y, minlength=classes).astype(np.float32)
    weight = (n / np.maximum(counts, 1) / classes)[y]
  w = np.zeros((d + 1, classes), np.float32)
  v = np.zeros_like(w)
  for _ in range(steps):
    logits = xb @ w
    logits -= logits.max(1, keepdims=True)
    p = np.exp(logits)
    p /= p.sum(1, keepdims=True)
    grad = xb.T @ ((p - onehot) * weight[:, None]) / n + l2 * np.concatenate([w[:-1], np.zeros((1, classes))])
    v = 0.9 * v + grad
    w -= lr * v
  return w


def predict(w: np.ndarray, x: np.ndarray) -> np.ndarray:
  return np.argmax(np.concatenate([x, np.ones((len(x), 1), np.float32)], 1) @ w, axis=1)


def ridge(x: np.ndarray, y: np.ndarray, l2: float = 10.0) -> np.ndarray:
  xb = np.concatenate([x, np.ones((len(x), 1), np.float32)], 1)
  reg = l2 * np.eye(xb.shape[1])
  reg[-1, -1] = 0
  return np.linalg.solve(xb.T @ xb + reg, xb.T @ y)


def macro_f1(y: np.ndarray, pred: np.ndarray, classes: int) -> tuple[float, list[float]]:
  f1 = []
  for c in range(classes):
    tp = np.sum((pred == c) & (y == c))
    fp, fn = np.sum((pred == c) & (y != c)), np.sum((pred != c) & (y == c))
    f1.append(0.0 if tp == 0 else 2 * tp / (2 * tp + fp + fn))
  present = [f for c, f in enumerate(f1) if np.any(y == c)]
  return float(np.mean(present)), f1


def _subsample(ids: np.ndarray, ds, every: int) -> np.ndarray:
  """Every `every`-th window of each episode (overlapping windows add little and cost reads)."""
  keep = []
  last_ep, k = None, 0
  for w in ids:
    ep = int(ds._w_episode[w])
    k = 0 if ep != last_ep else k + 1
    last_ep = ep
    if k % every == 0:
      keep.append(w)
  return np.asarray(keep, np.int64)


def classification(ds, sensor: str, every: int, groups: bool = False) -> dict:
  tr = _subsample(ds.windows("classification", "train", (sensor,)), ds, every)
  te = _subsample(ds.windows("classification", "test", (sensor,)), ds, every)
  if not len(tr) or not len(te):
    return {"skipped": "no train/test windows"}
  ftr, fte = stored_features(ds, sensor, tr), stored_features(ds, sensor, te)
  ytr, yte = ds.labels(tr, sensor)["object_id"], ds.labels(te, sensor)["object_id"]

  def top1(cols) -> tuple[float, float]:
    xtr, xte = _standardise(ftr[:, cols], fte[:, cols])
    w = softmax_regression(xtr, ytr, 20)
    return (round(float(np.mean(predict(w, xte) == yte)), 4), round(float(np.mean(predict(w, xtr) == ytr)), 4))

  everything = np.arange(ftr.shape[1])
  test, train = top1(everything)
  out = {"top1": test, "train_top1": train, "chance": 0.05,
         "train_windows": int(len(tr)), "test_windows": int(len(te))}
  if groups:
    out["groups"] = {name: {"alone": top1(cols)[0], "all_but": top1(np.setdiff1d(everything, cols))[0]}
                     for name, cols in feature_groups(ds.sensor_specs[sensor]).items()}
  return out


def force(ds, sensor: str, every: int) -> dict:
  tr = _subsample(ds.windows("force", "train", (sensor,)), ds, every)
  te = _subsample(ds.windows("force", "test", (sensor,)), ds, every)
  if not len(tr) or not len(te):
    return {"skipped": "no train/test windows"}
  xtr, xte = _standardise(stored_features(ds, sensor, tr), stored_features(ds, sensor, te))
  ytr, yte = ds.labels(tr, sensor)["wrench"][:, :3], ds.labels(te, sensor)["wrench"][:, :3]
  pred = np.concatenate([xte, np.ones((len(xte), 1), np.float32)], 1) @ ridge(xtr, ytr)
  mae = np.abs(pred - yte).mean(0)
  base = np.abs(ytr.mean(0) - yte).mean(0)
  return {"mae_xyz": [round(float(v), 3) for v in mae], "mae_3d": round(float(mae.mean()), 3),
          "mean_baseline_mae_xyz": [round(float(v), 3) for v in base],
          "mean_baseline_mae_3d": round(float(base.mean()), 3),
          "test_normal_range_n": [round(float(-yte[:, 2].max()), 2), round(float(-yte[:, 2].min()), 2)],
          "train_windows": int(len(tr)), "test_windows": int(len(te))}


def slip(ds, sensor: str, every: int) -> dict:
  tr = _subsample(ds.windows("slip", "train", (sensor,)), ds, every)
  te = _subsample(ds.windows("slip", "test", (sensor,)), ds, every)
  if not len(tr) or not len(te):
    return {"skipped": "no train/test windows"}
  xtr, xte = _standardise(stored_features(ds, sensor, tr), stored_features(ds, sensor, te))
  ytr, yte = ds.labels(tr, sensor)["slip"].astype(int), ds.labels(te, sensor)["slip"].astype(int)
  w = softmax_regression(xtr, ytr, 3, balanced=True)
  f1, per = macro_f1(yte, predict(w, xte), 3)
  majority = np.full_like(yte, np.bincount(ytr, minlength=3).argmax())
  f1_major, _ = macro_f1(yte, majority, 3)
  return {"macro_f1": round(f1, 4), "f1_static_incipient_slide": [round(v, 4) for v in per],
          "majority_macro_f1": round(f1_major, 4),
          "test_class_counts": np.bincount(yte, minlength=3).tolist()}


def run(data: Path, every: int = 2, groups: bool = False) -> dict:
  ds = hpt_store.open_dataset(data)
  out = {"dataset": str(data), "preset": ds.manifest["provenance"].get("preset", {}).get("name"),
         "window_subsample": every, "classification": {}, "force": {}, "slip": {}}
  names = [s for s in ds.sensor_names]
  for s in names:
    if sensor_registry.get(s).pretrain:
      out["classification"][s] = classification(ds, s, every, groups)
  for s in names:
    out["force"][s] = force(ds, s, every)
    out["slip"][s] = slip(ds, s, every)
  return out


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--data", help="an HPT dataset (default: simulate --preset into a temp folder)")
  ap.add_argument("--preset", default="small", help="HPT-sim preset to simulate without --data")
  ap.add_argument("--seed", type=int, default=0, help="simulator seed without --data")
  ap.add_argument("--every", type=int, default=2, help="use every n-th window of an episode")
  ap.add_argument("--groups", action="store_true",
                  help="also score classification on each group of statistics alone and on all but it")
  args = ap.parse_args(argv)
  t0 = time.perf_counter()
  if args.data:
    result = run(Path(args.data), args.every, args.groups)
  else:
    from data_pipelines.sim import simulator
    with tempfile.TemporaryDirectory() as tmp:
      path = simulator.generate(Path(tmp) / args.preset, preset=args.preset, seed=args.seed)
      result = run(path, args.every, args.groups)
  result["seconds"] = round(time.perf_counter() - t0, 1)
  print(json.dumps(result, indent=1))
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  sys.exit(main())
