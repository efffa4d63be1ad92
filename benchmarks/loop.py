"""What the training loop loses outside `train_step` (data, logging, checkpoints, figures), as JSON.

Usage:
  python -m benchmarks.loop --config experiments/configs/htt_cpu.py --steps 280 --json
  python -m benchmarks.loop --config experiments/configs/htt_cpu.py --data_root DIR

Runs the real `htt_jax.trainer.train` for `--steps` steps (config.total_steps is set to it; the
log / checkpoint / figure periods stay the config's, so at the default 280 steps the window
holds the CPU default's checkpoint at step 200 and figure at step 250) and stamps every call
of the jitted step. The trainer blocks on the metrics every `log_every` steps, so the call
after such a flush starts once every earlier step has finished: the time between two such
calls is the exact loop time of the steps between them. Loop time is taken from the first
flush after `--skip` steps to the last flush before the end (compilation and start-up are
reported apart; the startup figure includes the bare-step timing before the run).

The same compiled step is timed alone before and after the run, back to back on a batch of the
same shapes, in both alpha phases, and the pure-step time of the loop's own mix of phases is compared with the loop:
  loop_efficiency = pure step time of the window's steps / loop time of the window,
in wall time and in process CPU time (all threads, the data threads included; on a CPU shared
with other jobs the CPU-time figure is the steadier one). Every log period is also reported on
its own, marked when it holds a checkpoint save or a figure.

Data: `--data_root`, else the cached simulated `small` set (~/.cache/htt_jax/hpt-sim-small-seed0)
if it exists, else a `tiny` set simulated into a temporary folder (the benchmark never generates
`small`, which the main job owns).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from absl import app, flags
from ml_collections import config_flags


class _TimedStep:
  """Wraps the jitted step; records the wall and process CPU time of every call (dispatch)."""

  def __init__(self, fn):
    self.fn, self.calls, self.cpu = fn, [], []

  def __call__(self, *args):
    self.calls.append(time.perf_counter())
    self.cpu.append(time.process_time())
    return self.fn(*args)


def pick_data_root(cfg, data_root: str, tmp: str) -> tuple[str, str]:
  """(root, how): an explicit store, the cached `small` set, or a fresh `tiny` one in `tmp`."""
  if data_root:
    return data_root, "--data_root"
  cached = Path(cfg.data.cache_dir).expanduser() / f"hpt-sim-small-seed{cfg.seed}"
  if (cached / "manifest.json").is_file():
    return str(cached), "cached small"
  from data_pipelines import simulator

  root = Path(tmp) / "hpt-sim-tiny"
  simulator.generate(root, preset="tiny", seed=cfg.seed, progress=False)
  return str(root), "tiny (small is not cached; generated here)"


def pure_step_times(captured, cfg, repeats: int = 20) -> dict[str, dict[str, float]]:
  """Wall and CPU seconds per step of the trainer's compiled step alone, back to back, per
  alpha phase: {"wall": {phase: s}, "cpu": {phase: s}}."""
  import jax
  import numpy as np

  from benchmarks.step import _phase_step
  from htt_jax import sharding
  from htt_jax.synthetic_batch import synthetic_batch

  model, mesh, abstract, init_fn, step_fn = captured
  out = {"wall": {}, "cpu": {}}
  with jax.set_mesh(mesh):
    batch = sharding.global_batch(mesh, synthetic_batch(model, cfg.batch_size))
    key = jax.random.key(cfg.seed)
    state = init_fn(key)
    for phase in ("mae", "align"):
      step0 = np.int32(_phase_step(cfg, phase))

      def run(state):
        return step_fn(state.replace(step=jax.device_put(step0, abstract.step.sharding)), batch, key)

      for _ in range(2):
        state, metrics = run(state)
      jax.block_until_ready(state)
      t0, c0 = time.perf_counter(), time.process_time()
      for _ in range(repeats):
        state, metrics = run(state)
      jax.block_until_ready((state, metrics))
      out["wall"][phase] = (time.perf_counter() - t0) / repeats
      out["cpu"][phase] = (time.process_time() - c0) / repeats
  return out


def measure(cfg, *, steps: int, skip: int, data_root: str = "", workdir: str = "") -> dict:
  import jax

  from htt_jax import schedules, trainer

  cfg = cfg.copy_and_resolve_references()
  if steps <= skip + 2 * cfg.log_every:
    raise ValueError(f"--steps={steps} must exceed --skip={skip} by two log periods "
                     f"({cfg.log_every} steps each)")
  cfg.total_steps = steps
  cfg.export_backbone = False  # a one-time cost after the last step, outside the window
  captured, stamps, pure_before = [], [], []
  real_build = trainer.build

  def build(c):
    model, tx, mesh, abstract, init_fn, step_fn = real_build(c)
    timed = _TimedStep(step_fn)
    captured.extend([model, mesh, abstract, init_fn, step_fn])
    stamps.append(timed)
    pure_before.append(pure_step_times(captured, c))  # compiles the step the trainer will use
    return model, tx, mesh, abstract, init_fn, timed

  with tempfile.TemporaryDirectory(prefix="htt-loop-") as tmp:
    root, how = pick_data_root(cfg, data_root, tmp)
    cfg.data.root = root
    trainer.build = build
    t_start = time.perf_counter()
    try:
      trainer.train(cfg, workdir or os.path.join(tmp, "workdir"))
    finally:
      trainer.build = real_build
    t_end = time.perf_counter()
    calls, cpu = stamps[0].calls, stamps[0].cpu
    # calls[s] is the dispatch of step s + 1; after a flush at step s it waits for every step <= s.
    flushes = [s for s in range(cfg.log_every, steps, cfg.log_every) if s >= skip]
    first, last = flushes[0], flushes[-1]
    after = pure_step_times(captured, cfg)
  # The bare step is timed before and after the run; their mean is the reference.
  pure = {kind: {ph: (pure_before[0][kind][ph] + after[kind][ph]) / 2 for ph in after[kind]}
          for kind in after}

  def alpha_positive(s):
    return float(schedules.align_weight(s, weight_max=cfg.align_weight_max,
                                        hold_steps=cfg.align_hold_steps,
                                        ramp_steps=cfg.align_ramp_steps)) > 0

  def pure_time(a, b, kind):  # the bare step's time for steps a+1..b (step indices a..b-1)
    return sum(pure[kind]["align" if alpha_positive(s) else "mae"] for s in range(a, b))

  windows = []
  for a, b in zip(flushes[:-1], flushes[1:]):
    events = [e for e, every in (("checkpoint", cfg.checkpoint_every), ("figure", cfg.figure_every))
              if every and any(s % every == 0 for s in range(a + 1, b + 1))]
    windows.append({"steps": [a, b], "events": events, "loop_s": calls[b] - calls[a],
                    "loop_cpu_s": cpu[b] - cpu[a], "pure_s": pure_time(a, b, "wall"),
                    "pure_cpu_s": pure_time(a, b, "cpu")})
  loop_s, loop_cpu = calls[last] - calls[first], cpu[last] - cpu[first]
  pure_s, pure_cpu = pure_time(first, last, "wall"), pure_time(first, last, "cpu")
  plain = [w for w in windows if not w["events"]]
  window = last - first
  n_align = sum(alpha_positive(s) for s in range(first, last))
  return {
      "batch_size": cfg.batch_size, "data": root, "data_source": how,
      "window_steps": [first, last], "window_phases": {"mae": window - n_align, "align": n_align},
      "checkpoint_every": cfg.checkpoint_every, "log_every": cfg.log_every,
      "figure_every": cfg.figure_every,
      "loop_s_per_step": loop_s / window, "loop_samples_per_s": cfg.batch_size * window / loop_s,
      "pure_step_s": pure["wall"], "pure_step_cpu_s": pure["cpu"],
      "pure_step_before_after": [pure_before[0], after],
      "pure_s_per_step_mix": pure_s / window, "pure_samples_per_s_mix": cfg.batch_size * window / pure_s,
      "loop_efficiency": pure_s / loop_s, "loop_overhead_frac": 1.0 - pure_s / loop_s,
      "loop_efficiency_cpu_time": pure_cpu / loop_cpu,
      "plain_windows_efficiency": sum(w["pure_s"] for w in plain) / sum(w["loop_s"] for w in plain),
      "plain_windows_efficiency_cpu_time": (sum(w["pure_cpu_s"] for w in plain)
                                            / sum(w["loop_cpu_s"] for w in plain)),
      "event_windows_extra_s": {"+".join(w["events"]): w["loop_s"] - w["pure_s"] for w in windows
                                if w["events"]},
      "windows": windows,
      "startup_to_first_step_s": calls[0] - t_start, "train_total_s": t_end - t_start,
      "devices": jax.device_count(),
  }


def _define_flags():
  """Command-line flags (defined only when run as a program)."""
  config_flags.DEFINE_config_file("config", "experiments/configs/htt_cpu.py", lock_config=True)
  flags.DEFINE_integer("steps", 280, "loop steps (config.total_steps is set to this)")
  flags.DEFINE_integer("skip", 20, "steps left out of the window (compilation, warm-up)")
  flags.DEFINE_string("data_root", "", "HPT store (default: cached small, else a fresh tiny)")
  flags.DEFINE_string("workdir", "", "trainer workdir (default: a temporary folder)")
  flags.DEFINE_bool("json", False, "print only the JSON result")
  flags.DEFINE_string("out", "", "also write the JSON here (atomically)")


def main(_):
  from benchmarks.step import write_json_atomic

  f = flags.FLAGS
  load = round(os.getloadavg()[0], 2)
  res = {"config": config_flags.get_config_filename(f["config"]), "overrides": sys.argv[1:],
         "load_avg_1min_before": load}
  res.update(measure(f.config, steps=f.steps, skip=f.skip, data_root=f.data_root, workdir=f.workdir))
  res["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
  if f.out:
    write_json_atomic(f.out, res)
  if f.json:
    print(json.dumps(res, indent=1))
  else:
    print(f"loop {res['loop_samples_per_s']:.1f} samples/s vs step alone {res['pure_samples_per_s_mix']:.1f}"
          f" samples/s over steps {res['window_steps']}: efficiency {res['loop_efficiency'] * 100:.1f} %"
          f" (load {load} -> {res['load_avg_1min_after']})")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
