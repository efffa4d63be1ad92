"""What a probe run leaves behind: result.json, result.md (mean ± std over seeds) and pictures
(confusion matrices for classification and slip, predicted-vs-true force scatter per axis)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# Metrics shown per task, in the paper's units (accuracy and F1 in %, force MAE in N).
TASK_METRICS = {
    "classification": ("accuracy",),
    "force": ("mae_3d", "mae_shear", "mae_normal", "mae_x", "mae_y", "mae_z"),
    "slip": ("macro_f1", "f1_static", "f1_incipient", "f1_slide", "accuracy"),
}
METRIC_LABELS = {
    "accuracy": "top-1 accuracy (%)", "mae_3d": "3-D MAE (N)", "mae_shear": "shear MAE (N)",
    "mae_normal": "normal MAE (N)", "mae_x": "x MAE (N)", "mae_y": "y MAE (N)", "mae_z": "z MAE (N)",
    "macro_f1": "macro-F1 (%)", "f1_static": "F1 static (%)", "f1_incipient": "F1 incipient (%)",
    "f1_slide": "F1 slide (%)",
}


def fmt(mean: float, std: float, metric: str) -> str:
  digits = 3 if metric.startswith("mae") else 2
  return f"{mean:.{digits}f} ± {std:.{digits}f}"


def markdown(result: dict) -> str:
  task = result["task"]
  s = result["summary"]
  lines = [f"# Probe: {result['method']} / {result['sensor']} / {task} ({result['mode']})", "",
           f"backbone: `{result['backbone']}`  ", f"data: `{result['data']['dir']}`  ",
           f"train windows: {result['data']['train_windows']}, test windows: "
           f"{result['data']['test_windows']}; seeds: {result['seeds']}  ",
           f"config: {json.dumps(result['config'])}", "",
           "| metric | mean ± std over seeds | per seed |", "|---|---|---|"]
  for m in TASK_METRICS[task]:
    if m in s:
      vals = ", ".join(f"{v:.3f}" if m.startswith("mae") else f"{v:.2f}" for v in s[m]["values"])
      lines.append(f"| {METRIC_LABELS[m]} | {fmt(s[m]['mean'], s[m]['std'], m)} | {vals} |")
  sel = result.get("selection")
  if sel:
    lines += ["", f"Selected on the validation fold ({sel['metric']}, seed {sel['seed']}): "
              f"augment {sel['chosen']['augment']}, lr {sel['chosen']['lr']:g}", "",
              "| augment | lr | val | test |", "|---|---|---|---|"]
    lines += [f"| {c['augment']}{'' if c['augmented'] else ' (not applied)'} | {c['lr']:g} | "
              f"{c['val']:.3f} | {c['test']:.3f} |" for c in sel["candidates"]]
  return "\n".join(lines) + "\n"


def _plt():
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  return plt


def save_confusion(path, confusion, class_names, title: str) -> Path:
  """Row-normalised confusion matrix (rows: true class) with counts in the cells."""
  plt = _plt()
  cm = np.asarray(confusion, np.float64)
  rates = cm / np.maximum(cm.sum(1, keepdims=True), 1)
  k = len(class_names)
  size = max(3.5, 0.38 * k + 1.5)
  fig, ax = plt.subplots(figsize=(size + 1, size))
  im = ax.imshow(rates, vmin=0, vmax=1, cmap="Blues")
  ax.set_xticks(range(k), class_names, rotation=90 if k > 4 else 0, fontsize=7 if k > 4 else 9)
  ax.set_yticks(range(k), class_names, fontsize=7 if k > 4 else 9)
  ax.set_xlabel("predicted")
  ax.set_ylabel("true")
  if k <= 6:
    for i in range(k):
      for j in range(k):
        ax.text(j, i, f"{int(cm[i, j])}", ha="center", va="center",
                color="white" if rates[i, j] > 0.5 else "black", fontsize=8)
  ax.set_title(title, fontsize=9)
  fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="fraction of the true class")
  fig.tight_layout()
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def save_force_scatter(path, f_true_Nx3, f_pred_Nx3, title: str) -> Path:
  """Predicted vs true force, one panel per axis, with the per-axis MAE."""
  plt = _plt()
  f_true, f_pred = np.asarray(f_true_Nx3), np.asarray(f_pred_Nx3)
  fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
  for a, (ax, name) in enumerate(zip(axes, ("fx", "fy", "fz"))):
    t, p = f_true[:, a], f_pred[:, a]
    lo, hi = float(min(t.min(), p.min())), float(max(t.max(), p.max()))
    ax.scatter(t, p, s=4, alpha=0.5)
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
    ax.set_xlabel(f"true {name} (N)")
    ax.set_ylabel(f"predicted {name} (N)")
    ax.set_title(f"{name}: MAE {np.abs(p - t).mean():.3f} N", fontsize=9)
  fig.suptitle(title, fontsize=10)
  fig.tight_layout()
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def save_pictures(out_dir, result: dict, y_true, y_pred, class_names) -> list[str]:
  """Pictures of the first seed's predictions; returns the file names written."""
  out_dir = Path(out_dir)
  title = f"{result['method']} {result['mode']} - {result['sensor']} {result['task']} (seed {result['seeds'][0]})"
  if result["task"] == "force":
    return [save_force_scatter(out_dir / "force_scatter.png", y_true, y_pred, title).name]
  cm = result["per_seed"][0]["confusion"]
  return [save_confusion(out_dir / "confusion.png", cm, class_names, title).name]
