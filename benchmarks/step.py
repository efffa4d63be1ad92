"""Speed of the jitted pretraining step against the machine's measured matmul peak, as JSON.

Usage:
  python -m benchmarks.step --config experiments/configs/htt_cpu.py --json
  python -m benchmarks.step --config experiments/configs/htt_paper.py --config.batch_size=8 --json
  python -m benchmarks.step --config experiments/configs/htt_paper.py --config.model.dtype_mm=bfloat16

The step is the trainer's own (`experiments.training.trainer.build`: mesh, shardings, donated state) fed a
structured synthetic batch (`htt_jax.pretraining.synthetic_batch`), so no dataset is needed. Two phases:
"align" (alpha_t > 0: MAE + alignment branch, the steady state of pretraining) and "mae"
(alpha_t = 0: the hold phase, where the alignment branch is skipped by `lax.cond`).

Reported: compile time; per phase the median of >= 10 blocked step times after warm-up, paired
samples/s from it, samples/s of back-to-back (unblocked) dispatch as the trainer runs it, the
analytic matmul FLOPs of the phase (`htt_jax.pretraining.flops`), achieved GFLOP/s and MFU against the
matmul peak measured in the same process just before and after (`benchmarks.peak`; the larger
of the two is the denominator, so load during one of them cannot inflate MFU); XLA's own
cost_analysis FLOPs; memory (XLA's buffer assignment, device peak where the backend reports it,
and the process's max RSS); the 1-minute load average before and after. On a shared CPU the
process CPU seconds per step (all threads) are reported too: other jobs inflate wall time far
more than the CPU work a step needs, so A/B comparisons of code changes read cpu_s_per_step.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import sys
import time

from absl import app, flags
from ml_collections import config_flags


def _phase_step(cfg, phase: str) -> int:
  """A step index whose alpha_t is 0 (mae) or the maximum (align)."""
  if phase == "mae":
    return 0
  if phase == "align":
    if cfg.align_weight_max <= 0:
      raise ValueError("phase 'align' needs config.align_weight_max > 0")
    return cfg.align_hold_steps + max(cfg.align_ramp_steps, 0)
  raise ValueError(f"unknown phase {phase!r}; use 'align' or 'mae'")


def memory_report(compiled) -> dict:
  """XLA's buffer assignment of the compiled step, and the device/process peaks (bytes)."""
  import jax

  out = {}
  try:
    m = compiled.memory_analysis()
    out.update({k: int(getattr(m, f"{k}_in_bytes")) for k in
                ("argument_size", "output_size", "alias_size", "temp_size", "generated_code_size")})
    out["xla_peak_estimate"] = (out["argument_size"] + out["output_size"] - out["alias_size"]
                                + out["temp_size"])
  except Exception as e:  # not every backend implements memory_analysis
    out["memory_analysis_error"] = repr(e)
  stats = jax.devices()[0].memory_stats() or {}
  if "peak_bytes_in_use" in stats:
    out["device_peak_bytes_in_use"] = int(stats["peak_bytes_in_use"])
  out["process_max_rss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
  return out


def build_step(cfg):
  """The trainer's (model, tx, mesh, abstract state, jitted init, jitted step) and where they
  came from. `experiments.training.trainer` imports the data and checkpoint stack (grain, orbax); where that
  is missing (a bare accelerator image) the same jit is built here, as `trainer.build` does."""
  try:
    from experiments.training import trainer
  except ImportError as e:
    import jax

    from experiments.training import sharding
    from experiments.training.model_summary import build_model
    from htt_jax.pretraining import optimizer
    from htt_jax.pretraining import train_step as ts

    model = build_model(cfg)
    tx = optimizer.make_optimizer(cfg.optim, cfg.total_steps)
    mesh = sharding.make_mesh(cfg.mesh)
    abstract = jax.eval_shape(lambda: ts.init_state(model, tx, jax.random.key(0)))
    state_sh = sharding.state_shardings(mesh, abstract)
    abstract = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract,
                            state_sh)
    batch_sh = {"+".join(p): {s: sharding.batch_sharding(mesh) for s in p} for p in model.pairs}
    init_fn = jax.jit(lambda key: ts.init_state(model, tx, key), out_shardings=state_sh)
    step_fn = jax.jit(ts.make_train_step(model, tx, cfg),
                      in_shardings=(state_sh, batch_sh, sharding.replicated(mesh)),
                      out_shardings=(state_sh, sharding.replicated(mesh)), donate_argnums=(0,))
    return (model, tx, mesh, abstract, init_fn, step_fn), f"benchmarks.step ({e})"
  return trainer.build(cfg), "experiments.training.trainer.build"


def measure(cfg, *, steps: int = 12, warmup: int = 3, phases=("align", "mae")) -> dict:
  """Compiles the trainer's step for `cfg` and times it per phase (no peak, no MFU).

  Returns {"compile_s", "xla_flops", "phases": {phase: {...}}, "memory": {...}, ...}.
  """
  import jax
  import numpy as np

  from experiments.training import sharding
  from experiments.training.model_summary import xla_flops
  from htt_jax.pretraining import flops
  from htt_jax.pretraining.synthetic_batch import synthetic_batch

  if steps < 10:
    raise ValueError(f"--steps={steps}: the median needs at least 10 timed steps")
  (model, _, mesh, abstract, init_fn, step_fn), built_by = build_step(cfg)
  out = {"step_built_by": built_by, "batch_size": cfg.batch_size, "dtype_mm": cfg.model.dtype_mm,
         "image_size": cfg.model.image_size, "devices": jax.device_count(),
         "tokens_per_sensor": {s.name: model.num_tokens(s.name) for s in model.specs},
         "phases": {}}
  with jax.set_mesh(mesh):
    batch = sharding.global_batch(mesh, synthetic_batch(model, cfg.batch_size))
    key = jax.random.key(0)
    t0 = time.perf_counter()
    compiled = step_fn.lower(abstract, batch, key).compile()
    out["compile_s"] = time.perf_counter() - t0
    out["xla_flops"] = xla_flops(compiled)
    state = init_fn(jax.random.key(cfg.seed))
    step_sharding = abstract.step.sharding
    for phase in phases:
      step0 = np.int32(_phase_step(cfg, phase))

      def run(state):
        # Reset the step so alpha_t stays in this phase; a scalar device_put costs microseconds.
        return compiled(state.replace(step=jax.device_put(step0, step_sharding)), batch, key)

      for _ in range(warmup):
        state, metrics = run(state)
      jax.block_until_ready(state)
      times = []
      cpu0 = time.process_time()
      for _ in range(steps):
        t0 = time.perf_counter()
        state, metrics = run(state)
        jax.block_until_ready((state, metrics))
        times.append(time.perf_counter() - t0)
      cpu_s = (time.process_time() - cpu0) / steps
      t0 = time.perf_counter()
      for _ in range(steps):  # back to back, as the trainer dispatches
        state, metrics = run(state)
      jax.block_until_ready((state, metrics))
      pipelined = (time.perf_counter() - t0) / steps
      alpha = float(metrics["alpha"])
      if (alpha > 0) != (phase == "align"):
        raise AssertionError(f"phase {phase!r} ran with alpha = {alpha}")
      f = flops.step_flops(model, cfg.batch_size, with_align=phase == "align")["total"]
      med = statistics.median(times)
      out["phases"][phase] = {
          "step_s_median": med, "step_s_min": min(times), "step_s_max": max(times),
          "cpu_s_per_step": cpu_s,
          "step_s_pipelined": pipelined, "samples_per_s": cfg.batch_size / med,
          "samples_per_s_pipelined": cfg.batch_size / pipelined,
          "analytic_flops": f, "achieved_gflops": f / med / 1e9, "alpha": alpha,
          "loss": float(metrics["loss"])}
    out["memory"] = memory_report(compiled)
  return out


def add_mfu(result: dict, peak: dict) -> dict:
  """Adds MFU against `peak["peak_gflops"][dtype_mm]` to every phase of a `measure` result, and
  on CPU the CPU-time MFU: FLOPs per CPU second of the step over those of the peak matmul."""
  dtype = result["dtype_mm"]
  gflops = peak["peak_gflops"].get(dtype)
  per_cpu_s = peak.get("peak_gflops_per_cpu_s", {}).get(dtype)
  result["peak_gflops"], result["peak_gflops_per_cpu_s"] = gflops, per_cpu_s
  for p in result["phases"].values():
    p["mfu"] = p["achieved_gflops"] / gflops if gflops else None
    if per_cpu_s and result.get("backend", "cpu") == "cpu":
      p["mfu_cpu_time"] = p["analytic_flops"] / p["cpu_s_per_step"] / 1e9 / per_cpu_s
  return result


def benchmark(cfg, *, steps=12, warmup=3, phases=("align", "mae"), peak_sizes=(512, 1024, 2048),
              with_peak=True) -> dict:
  """Peak, step, peak again, in one process; MFU against the larger peak."""
  import jax

  from benchmarks import peak as peak_lib
  from experiments.runtime import allocator

  dtype = cfg.model.dtype_mm
  res = {"backend": jax.default_backend(), "device_kind": jax.devices()[0].device_kind,
         "load_avg_1min_before": round(os.getloadavg()[0], 2),
         "host_allocator": allocator.loaded(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
         "matmul_precision": str(jax.config.jax_default_matmul_precision)}
  peaks = []
  if with_peak:
    peaks.append(peak_lib.measure((dtype,), peak_sizes, model_shapes=False))
  res.update(measure(cfg, steps=steps, warmup=warmup, phases=phases))
  if with_peak:
    peaks.append(peak_lib.measure((dtype,), peak_sizes, model_shapes=False))
    res["peak_gflops_before_after"] = [p["peak_gflops"].get(dtype) for p in peaks]
    best = lambda key: max(p[key].get(dtype) or 0.0 for p in peaks) or None
    add_mfu(res, {"peak_gflops": {dtype: best("peak_gflops")},
                  "peak_gflops_per_cpu_s": {dtype: best("peak_gflops_per_cpu_s")}})
  res["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
  return res


def run_subprocess(args, *, env=None, cpus=None, timeout_s=None) -> dict:
  """`python -m benchmarks.step ARGS` in its own process (pinned to `cpus` if given, with `env`
  if given): its JSON result. For comparisons where runs must not warm or share a process."""
  import subprocess
  import tempfile

  repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  with tempfile.TemporaryDirectory(prefix="htt-step-") as tmp:
    out = os.path.join(tmp, "step.json")
    cmd = [sys.executable, "-m", "benchmarks.step", *args, "--out", out]
    pin = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
    proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=timeout_s,
                          preexec_fn=pin)
    if proc.returncode:
      raise RuntimeError(f"{' '.join(cmd)} failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    with open(out) as f:
      return json.load(f)


def _summary_lines(res: dict) -> list[str]:
  lines = [f"compile {res['compile_s']:.1f} s | batch {res['batch_size']} | {res['dtype_mm']} | "
           f"peak {res.get('peak_gflops') or float('nan'):.1f} GFLOP/s | load "
           f"{res['load_avg_1min_before']} -> {res['load_avg_1min_after']}"]
  for name, p in res["phases"].items():
    mfu = p.get("mfu")
    cpu_mfu = p.get("mfu_cpu_time")
    lines.append(f"{name:5s}: {p['step_s_median'] * 1e3:.1f} ms/step | {p['samples_per_s']:.1f} "
                 f"samples/s | {p['analytic_flops'] / 1e9:.1f} GFLOP | {p['achieved_gflops']:.1f} "
                 f"GFLOP/s | MFU {mfu * 100 if mfu else float('nan'):.1f} % | CPU s/step "
                 f"{p['cpu_s_per_step']:.3f} (CPU-time MFU {cpu_mfu * 100 if cpu_mfu else float('nan'):.1f} %)")
  return lines


def _define_flags():
  """Command-line flags (defined only when run as a program, so other benchmarks can import
  this module's functions)."""
  config_flags.DEFINE_config_file("config", "experiments/configs/htt_cpu.py", "run config whose step is timed",
                                  lock_config=True)
  flags.DEFINE_bool("json", False, "print only the JSON result")
  flags.DEFINE_integer("steps", 12, "timed steps per phase (median over them; at least 10)")
  flags.DEFINE_integer("warmup", 3, "untimed steps per phase before timing")
  flags.DEFINE_list("phases", ["align", "mae"], "phases to time: align (alpha > 0), mae (alpha = 0)")
  flags.DEFINE_list("peak_sizes", ["512", "1024", "2048"], "square matmul sides for the peak")
  flags.DEFINE_bool("peak", True, "measure the matmul peak (and MFU) in the same process")
  flags.DEFINE_string("out", "", "also write the JSON here (atomically)")


def main(_):
  from experiments.runtime import files

  f = flags.FLAGS
  cfg = f.config
  res = {"config": config_flags.get_config_filename(f["config"]), "overrides": sys.argv[1:]}
  res.update(benchmark(cfg, steps=f.steps, warmup=f.warmup, phases=tuple(f.phases),
                       peak_sizes=tuple(int(s) for s in f.peak_sizes), with_peak=f.peak))
  if f.out:
    files.write_json_atomic(f.out, res)
  if f.json:
    print(json.dumps(res, indent=1))
  else:
    print("\n".join(_summary_lines(res)))


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  _define_flags()
  app.run(main)
