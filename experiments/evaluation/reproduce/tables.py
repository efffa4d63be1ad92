"""The paper's tables rebuilt from probe results: Table 1 (classification), Table 2 (force 3-D MAE
and slip macro-F1), appendix Tables A1 (force per axis) and A2 (slip per class), their
linear-probe counterparts, and the new-sensor table (Q5). Markdown, mean ± std over seeds; best
per column in bold, second underlined, as in the paper.

`results` maps (mode, method, sensor, task) -> a probe result dict (see `experiments.evaluation.probe.run.probe`).
"""

from __future__ import annotations

import numpy as np

SENSOR_NAMES = {"xela": "Xela", "tac02": "TAC-02", "dtact9": "9DTact", "gsmini": "GSMini",
                "gelsight": "GelSight (unseen)"}
LOWER_IS_BETTER = ("mae_3d", "mae_normal", "mae_shear", "mae_x", "mae_y", "mae_z")


def values(results, mode, method, sensor, task, metric):
  """Per-seed values of one metric, or None if that probe did not run."""
  r = results.get((mode, method, sensor, task))
  if r is None or metric not in r["summary"]:
    return None
  return np.asarray(r["summary"][metric]["values"], np.float64)


def stat(results, mode, method, sensor, task, metric):
  """(mean, std) over seeds; for sensor "overall" the per-seed mean over `sensor` columns."""
  v = values(results, mode, method, sensor, task, metric)
  if v is None:
    return None
  return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def overall(results, mode, method, sensors, task, metric):
  """Mean over sensors per seed, then mean ± std over seeds (None if any sensor is missing)."""
  per = [values(results, mode, method, s, task, metric) for s in sensors]
  if any(p is None for p in per) or len({p.size for p in per}) != 1:
    return None
  v = np.mean(per, axis=0)
  return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def _fmt(ms, metric):
  if ms is None:
    return "n/a"
  digits = 3 if metric in LOWER_IS_BETTER else 2
  return f"{ms[0]:.{digits}f} ± {ms[1]:.{digits}f}"


def _rank_marks(cells: list, metric) -> list[str]:
  """Bold the best mean, underline the second best (ties, at the printed precision, share a
  mark; a column where every value ties gets none)."""
  digits = 3 if metric in LOWER_IS_BETTER else 2
  means = {i: round(c[0], digits) for i, c in enumerate(cells) if c is not None}
  levels = sorted(set(means.values()), reverse=metric not in LOWER_IS_BETTER)
  marks = [_fmt(c, metric) for c in cells]
  if len(levels) >= 2:
    for i, m in means.items():
      if m == levels[0]:
        marks[i] = f"**{marks[i]}**"
      elif m == levels[1]:
        marks[i] = f"<u>{marks[i]}</u>"
  return marks


def method_by_sensor_table(results, mode, methods, sensors, task, metric, labels=None) -> str:
  """Rows: methods; columns: sensors + Overall."""
  cols = [[stat(results, mode, m, s, task, metric) for m in methods] for s in sensors]
  cols.append([overall(results, mode, m, sensors, task, metric) for m in methods])
  marked = [_rank_marks(c, metric) for c in cols]
  head = "| Method | " + " | ".join(SENSOR_NAMES.get(s, s) for s in sensors) + " | Overall |"
  lines = [head, "|---" * (len(sensors) + 2) + "|"]
  for i, m in enumerate(methods):
    lines.append(f"| {(labels or {}).get(m, m)} | " + " | ".join(col[i] for col in marked) + " |")
  return "\n".join(lines)


def table_2(results, mode, methods, sensors, labels=None) -> str:
  """Force 3-D MAE (N, lower better) and slip macro-F1 (%, higher better) side by side."""
  parts = []
  for task, metric, title in (("force", "mae_3d", "Force estimation (3-D MAE, N, lower is better)"),
                              ("slip", "macro_f1", "Slip detection (macro-F1, %, higher is better)")):
    parts.append(f"*{title}*\n\n" + method_by_sensor_table(results, mode, methods, sensors, task,
                                                            metric, labels))
  return "\n\n".join(parts)


def full_table(results, mode, methods, sensors, task, rows, labels=None) -> str:
  """Appendix layout: rows sensor x metric, columns methods (best per row marked)."""
  head = "| Sensor | Metric | " + " | ".join((labels or {}).get(m, m) for m in methods) + " |"
  lines = [head, "|---" * (len(methods) + 2) + "|"]
  for s in sensors:
    for metric, name in rows:
      cells = _rank_marks([stat(results, mode, m, s, task, metric) for m in methods], metric)
      lines.append(f"| {SENSOR_NAMES.get(s, s)} | {name} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


FORCE_ROWS = (("mae_3d", "3D"), ("mae_normal", "Normal"), ("mae_shear", "Shear"))
SLIP_ROWS = (("macro_f1", "Macro-F1"), ("f1_static", "F1 static"), ("f1_incipient", "F1 incipient"),
             ("f1_slide", "F1 slide"))


def unseen_table(results, mode, sensor, methods) -> str:
  head = ("| Method | Classification top-1 (%) | Force 3-D MAE (N) | Slip macro-F1 (%) |")
  lines = [head, "|---|---|---|---|"]
  cols = [[stat(results, mode, m, sensor, t, k) for m in methods]
          for t, k in (("classification", "accuracy"), ("force", "mae_3d"), ("slip", "macro_f1"))]
  marked = [_rank_marks(c, k) for c, k in zip(cols, ("accuracy", "mae_3d", "macro_f1"))]
  for i, m in enumerate(methods):
    lines.append(f"| {m} | " + " | ".join(col[i] for col in marked) + " |")
  return "\n".join(lines)


def _slip_support(results, sensors) -> str:
  out = []
  for s in sensors:
    for (mode, method, sensor, task), r in results.items():
      if sensor == s and task == "slip" and r["per_seed"] and "support" in r["per_seed"][0]:
        sup = r["per_seed"][0]["support"]
        out.append(f"{SENSOR_NAMES.get(s, s)} {sup[0]}/{sup[1]}/{sup[2]}")
        break
  return ", ".join(out)


def _head_text(head: str) -> str:
  if head == "lp":
    return "linear, initialised with the seed's linear probe (LP-FT)"
  return "MLP, zero-initialised output"


def all_tables(results, sensors, meta) -> str:
  """The whole tables.md."""
  scale = meta["scale"]
  ft, lin = scale["finetune"], scale["linear"]
  fto = scale.get("finetune_optical") or ft
  methods = ["Scratch", "MAE", "HTT"]
  labels = {"MAE": "MAE (ours)", "HTT": "HTT (ours)"}
  lin_labels = {"Scratch": "Random weights", "MAE": "MAE (ours)", "HTT": "HTT (ours)",
                "Raw": "Raw-signal statistics"}
  lin_methods = ["Raw", *methods]
  parts = [
      f"# HTT tables reproduced on simulated data (scale `{scale['name']}`)",
      "",
      f"Data: `{meta['data']}`. Backbones: {', '.join(f'{k} `{v}`' for k, v in meta['backbones'].items())}.",
      f"Finetune (the paper's protocol: E_i + T + head trained jointly; head "
      f"{_head_text(ft['head'])}): {scale['finetune_seeds']} seeds x {ft['steps']} steps x "
      f"{ft['batch_size']} windows at lr {ft['lr']:g} for taxel sensors, {fto['steps']} x "
      f"{fto['batch_size']} at lr {fto['lr']:g} for optical ones"
      + "".join(f"; {task} {taxel} (taxel) / {optical} (optical) steps"
                for task, taxel, optical in scale.get("task_steps") or ())
      + "".join(f"; {task} at lr {taxel:g} (taxel) / {optical:g} (optical)"
                for task, taxel, optical in scale.get("task_lr") or ())
      + f". Linear probe (frozen "
      f"backbone, standardised mean-pooled tokens): {scale['linear_seeds']} seeds x {lin['steps']} "
      f"steps x {lin['batch_size']}; Raw-signal statistics = the same linear probe on pose-invariant "
      f"statistics of the stored windows (`experiments.evaluation.raw_features`). "
      f"Scratch = the same E_i + T architecture randomly initialised per "
      f"seed and trained with the head. Mean ± std over seeds (std with ddof = 1); Overall = mean "
      f"over the four sensors per seed. T3 and SITR (external optical-only models pretrained on real "
      f"data) are not reproduced. Wall time of this invocation {meta['wall_seconds'] / 60:.1f} min "
      f"(CPU time {meta.get('cpu_seconds', float('nan')) / 60:.1f} min; finished pieces of "
      f"earlier invocations are reused).",
      "",
      "## Table 1 analogue: object classification (20-class top-1 accuracy, %, finetuned)", "",
      method_by_sensor_table(results, "finetune", methods, sensors, "classification", "accuracy", labels),
      "", "## Table 2 analogue: force and slip (finetuned)", "",
      table_2(results, "finetune", methods, sensors, labels),
      "", "## Table A1 analogue: force estimation, full (test MAE in N, finetuned)", "",
      full_table(results, "finetune", methods, sensors, "force", FORCE_ROWS, labels),
      "", "## Table A2 analogue: slip detection, full (test F1, %, finetuned)", "",
      full_table(results, "finetune", methods, sensors, "slip", SLIP_ROWS, labels),
      "", f"Slip test windows per class (static/incipient/slide): {_slip_support(results, sensors)}.",
      "", "## Linear probes (frozen backbone) — classification, %", "",
      method_by_sensor_table(results, "linear", lin_methods, sensors, "classification", "accuracy",
                             lin_labels),
      "", "## Linear probes — force and slip", "",
      table_2(results, "linear", lin_methods, sensors, lin_labels),
      "", "## Linear probes — slip per class (F1, %)", "",
      full_table(results, "linear", lin_methods, sensors, "slip", SLIP_ROWS, lin_labels),
  ]
  unseen = meta.get("unseen") or {}
  if unseen:
    s = unseen["sensor"]
    um = ["Scratch", "HTT zero-shot", "HTT adapted"]
    parts += ["", f"## New sensor (Q5): `{s}`, never seen in pretraining", "",
              f"HTT zero-shot = the `{unseen['zero_shot_from']}` encoder applied to `{s}` windows "
              f"unchanged; HTT adapted = a new `{s}` encoder (+ decoder) trained with the MAE loss "
              f"against HTT's frozen trunk on unlabelled `{s}` pretrain windows (final MAE loss "
              f"{(unseen.get('adapted_curve') or [{}])[-1].get('mae', float('nan')):.3f}). "
              f"Classification uses simulated `{s}` grasps of the 20 objects "
              f"(`experiments.evaluation.unseen_sensor`).", "",
              "*Finetuned*", "", unseen_table(results, "finetune", s, um), "",
              "*Linear probe (Scratch = random weights)*", "", unseen_table(results, "linear", s, um)]
  phases = meta.get("phases") or {}
  if phases:
    parts += ["", "## Wall time per phase (s)", "",
              "| phase | seconds |", "|---|---|"] + [f"| {k} | {v:.0f} |" for k, v in phases.items()]
  return "\n".join(parts) + "\n"
