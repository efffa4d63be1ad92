"""XLA:CPU options against XLA's defaults on the jitted step: speed in alternating runs, and numerics.

Usage:
  python -m benchmarks.xla_options --config experiments/configs/htt_cpu.py --repeats 3 --out F.json
  python -m benchmarks.xla_options --options=--xla_cpu_use_onednn=true --numerics_steps 50
  python -m benchmarks.xla_options --config experiments/configs/htt_paper.py --batch_size 8 --numerics_steps 0

XLA's defaults ("") and each option set (`--options`, repeatable, flags separated by spaces;
default: CANDIDATES) run `benchmarks.step --phases align` each in its own process, alternating
(defaults, set 1, set 2, ..., defaults, ...) for `--repeats` rounds, with HTT_XLA_OPTIONS=none so
that exactly the set given is in effect. Then, unless `--numerics_steps 0`, every set runs that
many steps of the config from one state and batch (`step_losses`, starting `--numerics_steps // 2`
steps before the alignment phase, so both phases are in it), and the largest relative difference
of its losses from the defaults' is set beside the 1e-5 that an option on by default must keep
(experiments/runtime/xla_options.py, tests/test_xla_options.py).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

# Options of this jaxlib's XLA:CPU (`XLA_FLAGS=--help`) that might change the step's speed.
CANDIDATES = (
    "--xla_cpu_use_onednn=true",  # oneDNN thunks for matmul fusions
    "--xla_cpu_experimental_ynn_fusion_type=reduce",  # matmuls through XLA's own (Eigen) dots, not YNNPACK
    "--xla_cpu_experimental_ynn_fusion_type=reduce --xla_cpu_use_onednn=true",  # ... and oneDNN there
    "--xla_cpu_experimental_xnn_graph_fusion_mode=XNN_GRAPH_FUSION_MODE_GREEDY",
    "--xla_cpu_enable_fast_math=true",
)
NUMERICS_RTOL = 1e-5


def step_losses(config_path: str, steps: int, batch_size: int | None = None) -> list[float]:
  """Losses of `steps` consecutive steps of the config's jitted step from its seed's state on one
  synthetic batch, starting steps // 2 before the alignment phase (this process's XLA_FLAGS)."""
  import importlib.util

  import jax
  import jax.numpy as jnp

  from experiments.training.model_summary import build_model
  from htt_jax.pretraining import optimizer
  from htt_jax.pretraining import train_step as ts
  from htt_jax.pretraining.synthetic_batch import synthetic_batch

  spec = importlib.util.spec_from_file_location("xla_options_config", config_path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  cfg = mod.get_config()
  if batch_size:
    cfg.batch_size = batch_size
  model = build_model(cfg)
  tx = optimizer.make_optimizer(cfg.optim, cfg.total_steps)
  batch = jax.tree.map(jnp.asarray, synthetic_batch(model, cfg.batch_size, seed=3))
  step_fn = jax.jit(ts.make_train_step(model, tx, cfg), donate_argnums=(0,))
  start = max(cfg.align_hold_steps - steps // 2, 0)
  state = ts.init_state(model, tx, jax.random.key(cfg.seed)).replace(step=jnp.int32(start))
  out = []
  for _ in range(steps):
    state, metrics = step_fn(state, batch, jax.random.key(1))
    out.append(metrics["loss"])
  return [float(v) for v in jax.device_get(out)]


def losses_in_subprocess(config_path: str, steps: int, xla_flags: str, batch_size: int | None = None,
                         timeout_s: float | None = None) -> list[float]:
  """`step_losses` in a fresh process whose XLA_FLAGS are exactly `xla_flags`."""
  repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = dict(os.environ, XLA_FLAGS=xla_flags, HTT_XLA_OPTIONS="none", PYTHONPATH=repo)
  code = ("import json, sys; from benchmarks.xla_options import step_losses; "
          "print(json.dumps(step_losses(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]) or None)))")
  proc = subprocess.run([sys.executable, "-c", code, config_path, str(steps), str(batch_size or 0)], cwd=repo,
                        env=env, capture_output=True, text=True, timeout=timeout_s)
  if proc.returncode:
    raise RuntimeError(f"step_losses with XLA_FLAGS={xla_flags!r} failed:\n{proc.stderr[-3000:]}")
  return json.loads(proc.stdout.strip().splitlines()[-1])


def max_relative_difference(a: list[float], b: list[float]) -> float:
  return max(abs(x - y) / max(abs(x), 1e-12) for x, y in zip(a, b, strict=True))


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--config", default="experiments/configs/htt_cpu.py", help="run config whose step is timed")
  parser.add_argument("--batch_size", type=int, default=None, help="paired samples per step (default: the config's)")
  parser.add_argument("--options", action="append", default=None,
                      help="an option set to try, its flags separated by spaces (repeatable; default: CANDIDATES)")
  parser.add_argument("--repeats", type=int, default=3, help="alternating rounds over the defaults and every set")
  parser.add_argument("--steps", type=int, default=10, help="timed steps per run (benchmarks.step; at least 10)")
  parser.add_argument("--warmup", type=int, default=3, help="untimed steps per run before timing")
  parser.add_argument("--numerics_steps", type=int, default=50,
                      help="steps whose losses are compared with the defaults' (0: no numerics check)")
  parser.add_argument("--timeout_s", type=float, default=1800.0, help="limit on each run's seconds")
  parser.add_argument("--out", default="", help="also write the JSON here (atomically)")
  args = parser.parse_args(argv)
  sets = [""] + [o.strip() for o in (args.options or CANDIDATES)]

  from benchmarks import step
  from experiments.runtime import allocator, files

  step_args = ["--config", args.config, "--phases=align", f"--steps={args.steps}", f"--warmup={args.warmup}"]
  if args.batch_size:
    step_args.append(f"--config.batch_size={args.batch_size}")
  runs = {s: [] for s in sets}
  for r in range(args.repeats):
    for s in sets:
      env = dict(os.environ, XLA_FLAGS=s, HTT_XLA_OPTIONS="none")
      res = step.run_subprocess(step_args, env=env, timeout_s=args.timeout_s)
      phase = res["phases"]["align"]
      runs[s].append({"samples_per_s": phase["samples_per_s"], "cpu_s_per_step": phase["cpu_s_per_step"],
                      "mfu": phase.get("mfu"), "loss": phase["loss"], "compile_s": res["compile_s"]})
      print(f"round {r + 1}/{args.repeats} [{s or 'XLA defaults'}]: {phase['samples_per_s']:.2f} samples/s",
            file=sys.stderr, flush=True)
  base = statistics.median(x["samples_per_s"] for x in runs[""])
  out = {"config": args.config, "batch_size": args.batch_size, "repeats": args.repeats,
         "host_allocator": allocator.loaded(), "load_avg_1min_after": round(os.getloadavg()[0], 2), "sets": {}}
  reference = None
  if args.numerics_steps:
    reference = losses_in_subprocess(args.config, args.numerics_steps, "", args.batch_size, args.timeout_s)
  for s in sets:
    med = statistics.median(x["samples_per_s"] for x in runs[s])
    entry = {"samples_per_s": [x["samples_per_s"] for x in runs[s]], "samples_per_s_median": med,
             "speedup_vs_defaults": med / base,
             "cpu_s_per_step_median": statistics.median(x["cpu_s_per_step"] for x in runs[s]),
             "mfu_median": statistics.median(x["mfu"] for x in runs[s]) if all(x["mfu"] for x in runs[s]) else None}
    if reference is not None and s:
      losses = losses_in_subprocess(args.config, args.numerics_steps, s, args.batch_size, args.timeout_s)
      entry["numerics_max_rel_diff"] = max_relative_difference(reference, losses)
      entry["numerics_ok"] = entry["numerics_max_rel_diff"] <= NUMERICS_RTOL
    out["sets"][s or "XLA defaults"] = entry
  if args.out:
    files.write_json_atomic(args.out, out)
  print(json.dumps(out, indent=1))
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  sys.exit(main())
