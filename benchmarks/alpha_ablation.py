"""The α ablation (issue 18, the paper's Q3 at CPU scale): pretrain the same config with several
α_max and probe each backbone; prints JSON, writes a Markdown table and a plot.

  python -m benchmarks.alpha_ablation --data DIR --out DIR [--alphas 0,0.03,0.1,0.3,1]
      [--seeds 1] [--config experiments/configs/htt_cpu.py] [--set mae_norm_pix_families=()]
      [--tasks classification,force,slip] [--finetune_steps 0]

For every α and pretraining seed: OUT/a<α>_s<seed>/ is the pretraining workdir (an unfinished one
resumes; a finished one is reused), then linear probes of its backbone's mean-pooled read-out
(`benchmarks.readout`, 3 probe seeds, weight decay chosen on the val fold) per sensor and task,
and, with --finetune_steps > 0, LP-FT finetuning of that many steps (2 probe seeds). The random-init
control (the same architecture at init) is probed once. Results: OUT/results.json, OUT/table.md,
OUT/alpha_ablation.png (one panel per task, one line per sensor, mean ± std over pretraining seeds).
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import readout
from experiments.evaluation.probe import metrics as probe_metrics
from experiments.runtime.files import write_json_atomic, write_text_atomic

SENSORS = ("xela", "tac02", "dtact9", "gsmini")


def parse_set(items) -> list[tuple[str, object]]:
  """['a.b=1', 'c=()'] -> [('a.b', 1), ('c', ())]: values are Python literals, else strings."""
  out = []
  for item in items:
    key, sep, value = item.partition("=")
    if not sep:
      raise ValueError(f"--set {item!r}: expected KEY=VALUE")
    try:
      out.append((key, ast.literal_eval(value)))
    except (ValueError, SyntaxError):
      out.append((key, value))
  return out


def pretrain(config_path: str, data_dir, workdir: Path, alpha: float, seed: int, overrides, log) -> Path:
  from experiments.evaluation.reproduce.run import load_config
  from experiments.training import trainer
  from htt_jax.backbone import is_backbone

  path = workdir / "backbone"
  if is_backbone(path):
    log(f"== α {alpha:g} seed {seed}: backbone found at {path}")
    return path
  cfg = load_config(config_path, data_dir, tuple(overrides) + (("align_weight_max", alpha), ("seed", seed)))
  log(f"== α {alpha:g} seed {seed}: pretraining {config_path} ({cfg.total_steps} steps) into {workdir}")
  summary = trainer.train(cfg, workdir)
  if not is_backbone(path):
    raise SystemExit(f"pretraining stopped at step {summary.get('end_step')}; run again to resume")
  return path


def finetune(bb, backbone_dir: Path, data_dir, sensor: str, task: str, steps: int) -> tuple[float, float]:
  """LP-FT finetuning of the loaded backbone `bb` for `steps` (2 seeds), the reproduction's CPU
  protocol but with `steps`: (mean, std) of the headline metric."""
  import dataclasses

  from experiments.evaluation.probe import run as probes
  from experiments.evaluation.probe.data import load_task
  from experiments.evaluation.reproduce.run import SCALES

  scale = SCALES["cpu"]
  cfg = dataclasses.replace(scale.probe_config("finetune", bb.model.spec(sensor).is_optical), steps=steps)
  data = load_task(data_dir, task, sensor, image_size=bb.model.config.image_size, norm_stats=bb.norm_stats[sensor])
  result, _ = probes.probe(probes.backbone_method(bb, sensor, "HTT", str(backbone_dir)), data, cfg, [0, 1],
                           log=None, lp_config=scale.linear)
  summary = result["summary"][probe_metrics.HEADLINE[task][0]]
  return summary["mean"], summary["std"]


def summarise(runs: dict, key: str) -> dict:
  """{alpha: {task/sensor: (mean, std over pretraining seeds)}} of runs[alpha][seed][key]."""
  out = {}
  for alpha, by_seed in runs.items():
    cells = {}
    for name in next(iter(by_seed.values()))[key]:
      values = [r[key][name]["mean"] for r in by_seed.values() if name in r[key]]
      cells[name] = (float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0)
    out[alpha] = cells
  return out


def table(res: dict) -> str:
  cols = list(res["random"])
  lines = [f"α ablation: {res['config']} on {res['data']}; {len(res['seeds'])} pretraining seed(s); "
           "mean-pooled linear probe (accuracy %, force 3-D MAE N, slip macro-F1 %), mean ± std over "
           "pretraining seeds",
           "", "| α_max | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|",
           "| random init | " + " | ".join(f"{res['random'][c]['mean']:.3g}" for c in cols) + " |"]
  for key, label in (("linear", ""), ("finetune", " (finetuned)")):
    for alpha, cells in res["summary"].get(key, {}).items():
      lines.append(f"| {alpha}{label} | " + " | ".join(
          f"{cells[c][0]:.3g} ± {cells[c][1]:.2g}" if c in cells else "" for c in cols) + " |")
  return "\n".join(lines) + "\n"


def plot(res: dict, path: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  tasks = sorted({c.split("/")[0] for c in res["random"]})
  fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
  alphas = sorted(res["summary"]["linear"], key=float)
  x = np.arange(len(alphas))
  for ax, task in zip(axes[0], tasks):
    for i, sensor in enumerate(res["sensors"]):
      name = f"{task}/{sensor}"
      if name not in res["random"]:
        continue
      m = np.array([res["summary"]["linear"][a][name][0] for a in alphas])
      s = np.array([res["summary"]["linear"][a][name][1] for a in alphas])
      line = ax.errorbar(x, m, yerr=s, marker="o", capsize=3, label=sensor)[0]
      ax.axhline(res["random"][name]["mean"], color=line.get_color(), ls=":", lw=1)
    ax.set_xticks(x, alphas)
    ax.set_xlabel("α_max")
    ax.set_title(f"{task} ({probe_metrics.HEADLINE[task][0]}); dotted: random init", fontsize=9)
  axes[0][0].legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def run(args, log) -> dict:
  out = Path(args.out).expanduser().resolve()
  out.mkdir(parents=True, exist_ok=True)
  results_path = out / "results.json"
  res = json.loads(results_path.read_text()) if results_path.is_file() else {}
  res.update({"config": args.config, "data": str(Path(args.data).resolve()), "sets": args.set,
              "alphas": args.alphas, "seeds": list(range(args.seeds)), "sensors": args.sensors,
              "tasks": args.tasks, "finetune_steps": args.finetune_steps})
  runs = res.setdefault("runs", {})
  overrides = parse_set(args.set)
  for alpha in args.alphas:
    for seed in range(args.seeds):
      rec = runs.setdefault(f"{alpha:g}", {}).setdefault(str(seed), {})
      bb = pretrain(args.config, args.data, out / f"a{alpha:g}_s{seed}", alpha, seed, overrides, log)
      if "linear" not in rec:
        t = time.perf_counter()
        r = readout.run(args.data, bb, args.sensors, args.tasks, [0, 1, 2], sets=["backbone/mean"], log=log)
        rec["linear"] = {k: v["backbone/mean"] for k, v in r["results"].items()}
        log(f"   linear probes: {time.perf_counter() - t:.0f} s")
        if "random" not in res:
          r = readout.run(args.data, bb, args.sensors, args.tasks, [0, 1, 2], sets=["random/mean"], log=log)
          res["random"] = {k: v["random/mean"] for k, v in r["results"].items()}
      if args.finetune_steps and rec.get("finetune_steps") != args.finetune_steps:
        from htt_jax.backbone import load_backbone
        loaded = load_backbone(bb)
        rec["finetune"] = {f"{task}/{sensor}": dict(zip(("mean", "std"), finetune(
            loaded, bb, args.data, sensor, task, args.finetune_steps)))
            for task in args.tasks for sensor in args.sensors}
        rec["finetune_steps"] = args.finetune_steps
      write_json_atomic(results_path, res)
  res["summary"] = {"linear": summarise(runs, "linear")}
  if args.finetune_steps:
    res["summary"]["finetune"] = summarise(
        {a: {s: r for s, r in by.items() if "finetune" in r} for a, by in runs.items()}, "finetune")
  write_json_atomic(results_path, res)
  write_text_atomic(out / "table.md", table(res))
  plot(res, out / "alpha_ablation.png")
  return res


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m benchmarks.alpha_ablation", description=__doc__.split("\n\n")[0])
  ap.add_argument("--data", required=True, help="HPT store (pretraining and the task splits)")
  ap.add_argument("--out", required=True, help="folder of the workdirs and results (rerun to resume)")
  ap.add_argument("--alphas", default="0,0.03,0.1,0.3,1", help="comma-separated α_max values")
  ap.add_argument("--seeds", type=int, default=1, help="pretraining seeds 0..N-1 per α")
  ap.add_argument("--config", default="experiments/configs/htt_cpu.py", help="pretraining config file")
  ap.add_argument("--set", action="append", default=[], help="config override KEY=VALUE (repeatable)")
  ap.add_argument("--sensors", default=",".join(SENSORS), help="comma-separated sensors to probe")
  ap.add_argument("--tasks", default="classification,force,slip", help="comma-separated downstream tasks")
  ap.add_argument("--finetune_steps", type=int, default=0, help="LP-FT finetuning steps per probe (0: linear only)")
  args = ap.parse_args(argv)
  args.alphas = [float(a) for a in args.alphas.split(",")]
  args.sensors, args.tasks = args.sensors.split(","), args.tasks.split(",")
  res = run(args, log=lambda s: print(s, file=sys.stderr, flush=True))
  print(json.dumps({k: res[k] for k in ("summary", "random")}, indent=1))
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc

  use_tcmalloc()
  sys.exit(main())
