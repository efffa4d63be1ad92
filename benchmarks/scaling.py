"""How the step's cost grows: with pairs (1, 2, 4), with tokens per sensor (image size), and
across 1, 2, 4 virtual CPU devices (weak scaling); JSON plus one PNG plot per sweep.

Usage:
  python -m benchmarks.scaling                                   # all three sweeps
  python -m benchmarks.scaling --sweeps pairs --per_pair 8 --out_dir benchmarks/results
  python -m benchmarks.scaling --config experiments/configs/htt_tiny.py --image_sizes 16,32

Every point is the trainer's step in the align phase (alpha > 0, the full objective), timed
as `benchmarks.step` does (median of >= 10 blocked steps), in its own subprocess so memory and
compile caches do not leak between points, and so the virtual device count can be set
(`--xla_force_host_platform_device_count`, read when JAX starts).
  pairs:   `--per_pair` samples per pair; 4 pairs need 8 sensors, so stand-in sensors are
           registered inside the subprocess: copies of xela / dtact9 / tac02 / gsmini named
           `<name>_b`, forming pairs C = (xela_b, dtact9_b) and D = (tac02_b, gsmini_b).
  tokens:  the 2 registry pairs at `--per_pair` samples each, optical side in `--image_sizes`
           (tokens per optical sensor = 2 * (side / 16)^2; taxel tokens stay 5 and 10).
  devices: `--per_device` samples per virtual device (weak scaling); the machine's cores are
           shared by all virtual devices, so ideal weak scaling on one host is constant
           samples/s, and the plot shows the parallel efficiency samples/s(N) / samples/s(1).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

EXTRA_PAIRS = (("xela_b", "dtact9_b"), ("tac02_b", "gsmini_b"))


def register_stand_ins() -> None:
  """Copies of the four registry sensors under `<name>_b` (same shapes and ratios)."""
  import dataclasses

  from htt_jax import sensors

  for pair in EXTRA_PAIRS:
    for name in pair:
      base = sensors.get(name[:-2])
      sensors.register(dataclasses.replace(base, name=name, layout=f"stand-in copy of {base.name}"))


def point_config(base_path: str, *, pairs: int, per_pair: int, image_size: int | None):
  """The base config with `pairs` pairs of `per_pair` samples each and the given image side."""
  import importlib.util

  from htt_jax import sensors

  spec = importlib.util.spec_from_file_location("scaling_base_config", base_path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  cfg = mod.get_config()
  all_pairs = tuple(sensors.PAIRS) + EXTRA_PAIRS
  if not 1 <= pairs <= len(all_pairs):
    raise ValueError(f"pairs={pairs}: between 1 and {len(all_pairs)}")
  cfg.pairs = all_pairs[:pairs]
  cfg.sensors = tuple(s for p in cfg.pairs for s in p)
  cfg.batch_size = per_pair * pairs
  if image_size:
    cfg.model.image_size = image_size
  return cfg


def run_point(args) -> dict:
  """One measurement (in the subprocess): JSON of benchmarks.step.measure for one setting."""
  import jax

  from benchmarks import step

  register_stand_ins()
  cfg = point_config(args.config, pairs=args.pairs, per_pair=args.per_pair,
                     image_size=args.image_size)
  res = step.measure(cfg, steps=args.steps, warmup=args.warmup, phases=("align",))
  res.update(pairs=args.pairs, per_pair=args.per_pair, load_avg_1min=round(os.getloadavg()[0], 2),
             backend=jax.default_backend())
  return res


def spawn(config, *, pairs, per_pair, image_size, devices, steps, warmup) -> dict:
  env = dict(os.environ)
  flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
  env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={devices}"])
  env.setdefault("JAX_PLATFORMS", "cpu")
  with tempfile.NamedTemporaryFile(suffix=".json") as out:
    cmd = [sys.executable, "-m", "benchmarks.scaling", "--point", "--config", config,
           "--pairs", str(pairs), "--per_pair", str(per_pair), "--image_size", str(image_size or 0),
           "--steps", str(steps), "--warmup", str(warmup), "--point_out", out.name]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode:
      raise RuntimeError(f"scaling point {cmd[3:]} failed:\n{proc.stderr[-3000:]}")
    with open(out.name) as f:
      res = json.load(f)
  res["virtual_devices"] = devices
  print(json.dumps({k: res[k] for k in ("pairs", "batch_size", "image_size", "devices")}
                   | {"step_s": res["phases"]["align"]["step_s_median"]}), file=sys.stderr, flush=True)
  return res


def _fit_line(xs, ys):
  """Least-squares y = a + b x; returns (a, b, max relative residual)."""
  n = len(xs)
  mx, my = sum(xs) / n, sum(ys) / n
  b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
  a = my - b * mx
  return a, b, max(abs(a + b * x - y) / y for x, y in zip(xs, ys))


def plot(path, title, xs, series, xlabel, ylabel, fit=None):
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(5, 3.6), dpi=110)
  for label, ys in series.items():
    ax.plot(xs, ys, "o-", label=label)
  if fit is not None:
    a, b = fit
    ax.plot(xs, [a + b * x for x in xs], "k--", lw=1, label=f"fit {a * 1e3:.0f} + {b * 1e3:.0f} x ms")
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  ax.set_title(title, fontsize=10)
  ax.set_xticks(xs)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  tmp = f"{path}.tmp.png"
  fig.savefig(tmp)
  plt.close(fig)
  os.replace(tmp, path)


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--config", default="experiments/configs/htt_cpu.py", help="base config file")
  parser.add_argument("--sweeps", default="pairs,tokens,devices", help="comma-separated sweeps to run")
  parser.add_argument("--per_pair", type=int, default=8, help="samples per pair (pairs, tokens)")
  parser.add_argument("--per_device", type=int, default=8, help="samples per device (devices)")
  parser.add_argument("--pair_counts", default="1,2,4", help="comma-separated pair counts, 1 to 4 (pairs)")
  parser.add_argument("--image_sizes", default="32,64,96", help="comma-separated optical sides in pixels (tokens)")
  parser.add_argument("--device_counts", default="1,2,4", help="comma-separated virtual CPU device counts (devices)")
  parser.add_argument("--steps", type=int, default=10, help="timed steps per point (median; at least 10)")
  parser.add_argument("--warmup", type=int, default=2, help="untimed steps per point before timing")
  parser.add_argument("--out_dir", default="benchmarks/results", help="folder for scaling.json and the plots")
  # one point, inside a subprocess
  parser.add_argument("--point", action="store_true", help=argparse.SUPPRESS)
  parser.add_argument("--pairs", type=int, default=2, help=argparse.SUPPRESS)
  parser.add_argument("--image_size", type=int, default=0, help=argparse.SUPPRESS)
  parser.add_argument("--point_out", default="", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.point:
    with open(args.point_out, "w") as f:
      json.dump(run_point(args), f)
    return 0

  from experiments.runtime import allocator
  from experiments.runtime.files import write_json_atomic

  os.makedirs(args.out_dir, exist_ok=True)
  common = dict(steps=args.steps, warmup=args.warmup)
  result = {"config": args.config, "load_avg_1min_before": round(os.getloadavg()[0], 2),
            "cpu_count": os.cpu_count(), "host_allocator": allocator.loaded()}
  sweeps = args.sweeps.split(",")
  if "pairs" in sweeps:
    counts = [int(c) for c in args.pair_counts.split(",")]
    pts = [spawn(args.config, pairs=p, per_pair=args.per_pair, image_size=None, devices=1, **common)
           for p in counts]
    times = [p["phases"]["align"]["step_s_median"] for p in pts]
    gflop = [p["phases"]["align"]["analytic_flops"] / 1e9 for p in pts]
    a, b, resid = _fit_line(counts, times)
    result["pairs"] = {"per_pair": args.per_pair, "pairs": counts, "step_s": times,
                       "analytic_gflop": gflop, "s_per_pair": [t / p for t, p in zip(times, counts)],
                       "linear_fit_s": {"intercept": a, "per_pair": b, "max_rel_residual": resid},
                       "points": pts}
    plot(os.path.join(args.out_dir, "scaling_pairs.png"),
         f"step time vs pairs ({args.per_pair} samples/pair, align phase)", counts,
         {"measured": times}, "pairs (sensors = 2 x pairs)", "step time (s)", fit=(a, b))
  if "tokens" in sweeps:
    sizes = [int(s) for s in args.image_sizes.split(",")]
    pts = [spawn(args.config, pairs=2, per_pair=args.per_pair, image_size=s, devices=1, **common)
           for s in sizes]
    tokens = [p["tokens_per_sensor"]["gsmini"] for p in pts]
    times = [p["phases"]["align"]["step_s_median"] for p in pts]
    result["tokens"] = {"image_sizes": sizes, "optical_tokens": tokens, "step_s": times,
                        "analytic_gflop": [p["phases"]["align"]["analytic_flops"] / 1e9 for p in pts],
                        "achieved_gflops": [p["phases"]["align"]["achieved_gflops"] for p in pts],
                        "points": pts}
    plot(os.path.join(args.out_dir, "scaling_tokens.png"),
         f"step time vs optical tokens (image side {sizes})", tokens,
         {"step time (s)": times}, "tokens per optical sensor", "step time (s)")
  if "devices" in sweeps:
    counts = [int(c) for c in args.device_counts.split(",")]
    pts = [spawn(args.config, pairs=2, per_pair=args.per_device * d // 2, image_size=None, devices=d,
                 **common) for d in counts]
    sps = [p["phases"]["align"]["samples_per_s"] for p in pts]
    result["devices"] = {"per_device": args.per_device, "devices": counts, "samples_per_s": sps,
                         "step_s": [p["phases"]["align"]["step_s_median"] for p in pts],
                         "efficiency": [s / sps[0] for s in sps], "points": pts}
    plot(os.path.join(args.out_dir, "scaling_devices.png"),
         f"weak scaling on {os.cpu_count()} cores ({args.per_device} samples/device)", counts,
         {"samples/s": sps}, "virtual CPU devices", "paired samples / s")
  result["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
  write_json_atomic(os.path.join(args.out_dir, "scaling.json"), result)
  print(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "points"} if isinstance(v, dict) else v
                    for k, v in result.items()}, indent=1))
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  sys.exit(main())
