"""The paper's downstream metrics (§5, appendix tables), in numpy, and their mean ± std over seeds.

  classification: top-1 accuracy (%) over windows.
  force: per-axis mean absolute error in newtons; "3-D MAE" = mean of the x, y, z MAEs,
    "shear" = mean of the x and y MAEs, "normal" = the z MAE.
  slip: per-class F1 (%) and macro-F1 = the unweighted mean over ALL classes of the task.
    A class that is neither in the labels nor in the predictions has F1 = 0 (its precision
    and recall are 0 / 0); this is scikit-learn's `f1_score(labels=all, zero_division=0)`
    and is how the paper's Scratch rows read (macro 29.80 = slide 89.4 / 3).
"""

from __future__ import annotations

import numpy as np

FORCE_AXES = ("x", "y", "z")
# The metric each task is reported and selected by, and whether lower is better.
HEADLINE = {"classification": ("accuracy", False), "force": ("mae_3d", True), "slip": ("macro_f1", False)}


def best_index(task: str, scores) -> int:
  """Index of the best of `scores` of `task`'s headline metric (lowest for force, highest
  otherwise); the first of ties. What a validation fold selects with."""
  scores = np.asarray(scores, np.float64)
  return int(np.argmin(scores) if HEADLINE[task][1] else np.argmax(scores))


def confusion_matrix(y_true, y_pred, num_classes: int) -> np.ndarray:
  """[num_classes, num_classes] int64 counts; rows are true classes, columns predictions."""
  y_true = np.asarray(y_true, np.int64).reshape(-1)
  y_pred = np.asarray(y_pred, np.int64).reshape(-1)
  if y_true.shape != y_pred.shape:
    raise ValueError(f"labels {y_true.shape} and predictions {y_pred.shape} differ in length")
  for name, y in (("labels", y_true), ("predictions", y_pred)):
    if y.size and (y.min() < 0 or y.max() >= num_classes):
      raise ValueError(f"{name} outside [0, {num_classes}): min {y.min()}, max {y.max()}")
  return np.bincount(y_true * num_classes + y_pred, minlength=num_classes ** 2).reshape(
      num_classes, num_classes)


def accuracy(y_true, y_pred) -> float:
  """Top-1 accuracy in percent."""
  y_true, y_pred = np.asarray(y_true).reshape(-1), np.asarray(y_pred).reshape(-1)
  if y_true.size == 0:
    raise ValueError("accuracy of an empty set")
  return float(100.0 * np.mean(y_true == y_pred))


def per_class_f1(y_true, y_pred, num_classes: int) -> np.ndarray:
  """[num_classes] F1 in percent; 0 where precision and recall are both undefined or zero."""
  cm = confusion_matrix(y_true, y_pred, num_classes).astype(np.float64)
  tp = np.diag(cm)
  denom = cm.sum(0) + cm.sum(1)  # predicted + true = 2 tp + fp + fn
  with np.errstate(invalid="ignore", divide="ignore"):
    f1 = np.where(denom > 0, 2.0 * tp / denom, 0.0)
  return 100.0 * f1


def classification_metrics(y_true, y_pred, num_classes: int) -> dict:
  return {"accuracy": accuracy(y_true, y_pred),
          "confusion": confusion_matrix(y_true, y_pred, num_classes).tolist()}


def slip_metrics(y_true, y_pred, class_names) -> dict:
  """macro_f1 and f1_<class> in percent, accuracy, confusion matrix."""
  f1 = per_class_f1(y_true, y_pred, len(class_names))
  out = {"macro_f1": float(f1.mean()), "accuracy": accuracy(y_true, y_pred)}
  out.update({f"f1_{c}": float(v) for c, v in zip(class_names, f1)})
  out["support"] = np.bincount(np.asarray(y_true, np.int64), minlength=len(class_names)).tolist()
  out["confusion"] = confusion_matrix(y_true, y_pred, len(class_names)).tolist()
  return out


def force_metrics(f_true_Nx3, f_pred_Nx3) -> dict:
  """mae_x, mae_y, mae_z, mae_3d, mae_shear, mae_normal in newtons."""
  f_true, f_pred = np.asarray(f_true_Nx3, np.float64), np.asarray(f_pred_Nx3, np.float64)
  if f_true.shape != f_pred.shape or f_true.ndim != 2 or f_true.shape[1] != 3:
    raise ValueError(f"force metrics need [N, 3] targets and predictions, got {f_true.shape} and "
                     f"{f_pred.shape}")
  mae = np.abs(f_pred - f_true).mean(axis=0)
  out = {f"mae_{a}": float(m) for a, m in zip(FORCE_AXES, mae)}
  out.update(mae_3d=float(mae.mean()), mae_shear=float(mae[:2].mean()), mae_normal=float(mae[2]))
  return out


def mean_std(values) -> tuple[float, float]:
  """Mean and sample standard deviation (ddof=1; 0 for a single value) over seeds."""
  v = np.asarray(values, np.float64)
  if v.size == 0:
    raise ValueError("mean_std of no values")
  return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def summarize(per_seed: list[dict]) -> dict:
  """{metric: {"mean", "std", "values"}} over seeds for every scalar metric of the runs."""
  keys = [k for k, v in per_seed[0].items() if isinstance(v, (int, float)) and k != "seed"]
  out = {}
  for k in keys:
    values = [float(r[k]) for r in per_seed]
    m, s = mean_std(values)
    out[k] = {"mean": m, "std": s, "values": values}
  return out
