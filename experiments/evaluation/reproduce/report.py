"""`report.md`: one page with the reproduction's claims, tables and figures (relative links, so it
reads on any code host and moves with its folder)."""

from __future__ import annotations

from pathlib import Path

from experiments.evaluation.reproduce.tables import SENSOR_NAMES


def _figure(out: Path, path: Path, caption: str) -> str | None:
  return f"![{caption}]({path.relative_to(out).as_posix()})" if path.is_file() else None


def _pretraining_figures(out: Path) -> list[str]:
  lines = []
  for name in ("MAE", "HTT"):
    figures = out / "pretrain" / name.lower() / "figures"
    recon = sorted(figures.glob("reconstructions_*.png"))
    for path, what in ((figures / "loss_curves.png", "loss curves"),
                       (recon[-1] if recon else figures / "-", "reconstructions at the last step")):
      line = _figure(out, path, f"{name} pretraining: {what}")
      if line:
        lines += [f"**{name} pretraining, {what}**", "", line, ""]
  return lines


def _probe_figures(out: Path, results: dict, sensors) -> list[str]:
  """The first seed's pictures of the finetuned probes, one row of links per task and method."""
  lines = []
  for (mode, method, sensor, task), result in sorted(results.items()):
    if mode != "finetune" or sensor not in sensors:
      continue
    folder = out / "probes" / mode / method / sensor / task
    for path in sorted(folder.glob("*.png")):
      line = _figure(out, path, f"{method} {SENSOR_NAMES.get(sensor, sensor)} {task}")
      if line:
        lines += [f"**{method}, {SENSOR_NAMES.get(sensor, sensor)}, {task}** (finetuned, seed "
                  f"{result['seeds'][0]})", "", line, ""]
  return lines


def _demote(md: str) -> str:
  """Headings one level down, under the report's own title."""
  return "\n".join("#" + line if line.startswith("#") else line for line in md.strip().splitlines())


def markdown(out: Path, tables: str, claims: str, results: dict, meta: dict) -> str:
  out = Path(out)
  minutes = meta.get("wall_seconds", 0) / 60
  lines = [f"# Reproduction (`--scale {meta['scale']['name']}`)", "",
           f"Data `{meta['data']}`; backbones {', '.join(f'{k} `{v}`' for k, v in meta['backbones'].items())}; "
           f"{minutes:.1f} min wall. Sections: claims, tables, pretraining figures, probe figures. "
           "Per-probe details (every seed, the configuration) are in `probes/<mode>/<method>/<sensor>/"
           "<task>/result.md`.", "",
           _demote(claims), "", _demote(tables), "", "## Pretraining", ""]
  lines += _pretraining_figures(out) or ["(no pretraining figures: the backbones were given)", ""]
  lines += ["## Probes", ""]
  lines += _probe_figures(out, results, meta["sensors"]) or ["(no finetuned probe pictures)", ""]
  return "\n".join(lines)
