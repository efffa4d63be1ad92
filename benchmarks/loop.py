"""What the training loop loses outside `train_step` (data, logging, checkpoints, figures), as JSON.

Usage:
  python -m benchmarks.loop --config experiments/configs/htt_cpu.py --steps 280 --json
  python -m benchmarks.loop --config experiments/configs/htt_cpu.py --data_root DIR

Runs the real `experiments.training.trainer.train` for `--steps` steps (config.total_steps is set to it; the
log / checkpoint / figure periods stay the config's, so at the default 280 steps the window,
steps 25-275, holds the CPU default's checkpoint and figure at step 150) and stamps every call of the jitted
step. The trainer blocks on the metrics every `log_every` steps, so the call after such a flush
starts once every earlier step has finished: the time between two such calls is the exact loop
time of the steps between them.

The reference is the same compiled step alone, measured inside the run so that it sees the
machine as the loop does (a shared machine drifts by several per cent over minutes): every
`--probe_every` steps (default 25: every flush that saves nothing, as this machine's speed moves
by tens of per cent within seconds), the benchmark copies the train state and runs the step
`--probe_repeats` + 2 times on the batch and at the step index about to be trained (the first
run lets the input pipeline fill its prefetch buffer; the others run back to back, as the
loop's steps do, and the mean time of the last `--probe_repeats`, timed from the end of the
one before them, is the probe: the step's own throughput), then the loop goes on with the real
state. Probe time is excluded from the loop time. The default 20 timed steps make the reference
nearly as long as the 25-step window it is compared with: this machine's speed moves by ±10 %
from one 5-step probe to the next, and of two equally noisy samples the shorter sets the error.
Each window between two probes is compared with the mean of its two probes (per alpha phase; a
phase neither end measured takes the nearest probe of that phase):
  loop_efficiency = pure step time of the window's steps / loop time of the window,
in wall time and in process CPU time (all threads, the data threads included), and in wall time
against one run-wide reference (the median probe of each phase), which a single slow probe
cannot move. The loop resumes
after a probe with a full prefetch buffer; that favours the loop by at most `prefetch` batches of
input work per window (~0.2 % of a 50-step CPU-default window). Each window also reports the
CPU time the hypervisor gave to other guests meanwhile (`steal_s`, from /proc/stat): on a shared
virtual machine that is time neither the loop nor the step had. And it splits each window's CPU
time by thread group (`threads_cpu_s`, see `thread_cpu_seconds`: XLA's threads, the loop's main
thread, Grain's, tensorstore's, the others), which says where the CPU outside the step went.

Data: `--data_root`, else the cached simulated `small` set (~/.cache/htt_jax/hpt-sim-small-seed0)
if it exists, else a `tiny` set simulated into a temporary folder (the benchmark never generates
`small`, which the main job owns).
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from absl import app, flags
from ml_collections import config_flags


def steal_seconds() -> float | None:
  """CPU time the hypervisor gave to other guests so far (all CPUs; /proc/stat), or None."""
  try:
    with open("/proc/stat") as f:
      fields = f.readline().split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK")
  except (OSError, IndexError, ValueError):
    return None


def thread_cpu_seconds() -> dict[str, float]:
  """This process's CPU time so far by thread group (Linux /proc): "xla" (XLA's compute threads),
  "native" (other threads started by C++ code, unnamed: jaxlib's runtime thread, ~14 ms per
  CPU-default step in the bare step too), "main" (the training loop's thread), "input" (Grain's
  reader and prefetch threads), "tensorstore" (its I/O and decode pool), "other" (other Python
  threads: Orbax, the figure thread, TensorBoard) and "exited" (threads gone since)."""
  tick = os.sysconf("SC_CLK_TCK")
  python = {t.native_id: t.name for t in threading.enumerate()}
  main = threading.main_thread().native_id
  out = dict.fromkeys(("xla", "native", "main", "input", "tensorstore", "other"), 0.0)
  for tid in os.listdir("/proc/self/task"):
    try:
      with open(f"/proc/self/task/{tid}/stat") as f:
        stat = f.read()
    except OSError:  # the thread ended meanwhile
      continue
    name, fields = stat[stat.index("(") + 1:stat.rindex(")")], stat[stat.rindex(")") + 2:].split()
    tid = int(tid)
    group = ("main" if tid == main else "xla" if name.startswith("tf_XLA")
             else "tensorstore" if name.startswith("ts_")
             else "native" if tid not in python
             else "input" if python[tid].startswith("grain") else "other")
    out[group] += (int(fields[11]) + int(fields[12])) / tick  # utime + stime
  out["exited"] = max(time.process_time() - sum(out.values()), 0.0)
  return out


def minor_faults() -> int:
  """This process's minor page faults so far (all threads): a step that gets fresh memory for
  its temporaries pays one per 4 KiB page it touches."""
  return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


class _ProbedStep:
  """Wraps the jitted step: stamps every call (wall and process CPU time) and, at the calls
  listed in `probe_at`, first times the bare step on a copy of the state."""

  def __init__(self, fn, probe_at: set[int], repeats: int, phase_of):
    self.fn, self.probe_at, self.repeats, self.phase_of = fn, probe_at, repeats, phase_of
    # entry of call c (= dispatch of step c + 1), before any probe: wall, CPU, minor faults
    self.calls, self.cpu, self.faults = [], [], []
    # call c -> {phase, wall_s, cpu_s and minflt per bare step, steal_s at the probe's start,
    #            threads_cpu_s of its timed steps, resume_*: counters when the probe ended}
    self.probes = {}

  def __call__(self, state, batch, key):
    import jax
    import jax.numpy as jnp

    c = len(self.calls)
    self.calls.append(time.perf_counter())
    self.cpu.append(time.process_time())
    self.faults.append(minor_faults())
    if c in self.probe_at:
      steal, threads = steal_seconds(), thread_cpu_seconds()
      # Every probe step runs at this step's index (its schedules, its alpha phase): a probe
      # just before alpha turns on must not time the other phase.
      pinned = lambda s: s.replace(step=jnp.copy(state.step))
      probe = jax.tree.map(jnp.copy, state)
      probe, _ = self.fn(pinned(probe), batch, key)  # untimed: the pipeline refills its buffer
      jax.block_until_ready(probe)
      # Timed back to back, as the loop runs them (each dispatch overlaps the step before), from
      # the end of one more untimed step, when the first timed one is already queued: the step's
      # steady throughput, slow steps included as a window's loop time includes them.
      probe, lead = self.fn(pinned(probe), batch, key)
      probe, metrics = self.fn(pinned(probe), batch, key)
      jax.block_until_ready(lead)
      t0, c0, f0, th0 = time.perf_counter(), time.process_time(), minor_faults(), thread_cpu_seconds()
      for _ in range(self.repeats - 1):
        probe, metrics = self.fn(pinned(probe), batch, key)
      jax.block_until_ready((probe, metrics))
      wall, cpu, faults = time.perf_counter() - t0, time.process_time() - c0, minor_faults() - f0
      th1 = thread_cpu_seconds()  # the timed steps' end and the next window's start
      del probe
      self.probes[c] = {"phase": self.phase_of(c), "wall_s": wall / self.repeats,
                        "cpu_s": cpu / self.repeats, "minflt": faults / self.repeats,
                        "timed_threads_cpu_s": {k: (v - th0[k]) / self.repeats
                                                for k, v in th1.items()},
                        "steal_s": steal, "threads_cpu_s": threads, "resume_threads_cpu_s": th1,
                        "resume_s": time.perf_counter(), "resume_cpu_s": time.process_time(),
                        "resume_minflt": minor_faults()}
    return self.fn(state, batch, key)


def pick_data_root(cfg, data_root: str, tmp: str) -> tuple[str, str]:
  """(root, how): an explicit store, the cached `small` set, or a fresh `tiny` one in `tmp`."""
  if data_root:
    return data_root, "--data_root"
  cached = Path(cfg.data.cache_dir).expanduser() / f"hpt-sim-small-seed{cfg.seed}"
  if (cached / "manifest.json").is_file():
    return str(cached), "cached small"
  from data_pipelines.sim import simulator

  root = Path(tmp) / "hpt-sim-tiny"
  simulator.generate(root, preset="tiny", seed=cfg.seed, progress=False)
  return str(root), "tiny (small is not cached; generated here)"


def measure(cfg, *, steps: int, skip: int, probe_every: int, probe_repeats: int,
            data_root: str = "", workdir: str = "") -> dict:
  import jax

  from experiments.training import trainer
  from htt_jax.pretraining import schedules

  cfg = cfg.copy_and_resolve_references()
  if probe_repeats < 1:
    raise ValueError(f"--probe_repeats={probe_repeats} must be at least 1")
  if probe_every % cfg.log_every:
    raise ValueError(f"--probe_every={probe_every} must be a multiple of log_every={cfg.log_every} "
                     f"(a probe needs the flush that precedes it)")
  # Flush steps from the first after `skip`, every `probe_every`; one that saves a checkpoint or
  # a figure moves on by a log period (an asynchronous save would still be running in the probe).
  first = -(-skip // cfg.log_every) * cfg.log_every
  probes = []
  for s in range(first, steps, probe_every):
    if any(every and s % every == 0 for every in (cfg.checkpoint_every, cfg.figure_every)):
      s += cfg.log_every
    if s < steps and s not in probes:
      probes.append(s)
  if len(probes) < 2:
    raise ValueError(f"--steps={steps} must hold two probes after --skip={skip} "
                     f"(every {probe_every} steps)")
  cfg.total_steps = steps
  cfg.export_backbone = False  # a one-time cost after the last step, outside the window

  def alpha_positive(s):  # step index s (the call that dispatches step s + 1)
    return float(schedules.align_weight(s, weight_max=cfg.align_weight_max,
                                        hold_steps=cfg.align_hold_steps,
                                        ramp_steps=cfg.align_ramp_steps)) > 0

  def phase_of(s):
    return "align" if alpha_positive(s) else "mae"

  wrapped = []
  real_build = trainer.build

  def build(c):
    model, tx, mesh, abstract, init_fn, step_fn = real_build(c)
    wrapped.append(_ProbedStep(step_fn, set(probes), probe_repeats, phase_of))
    return model, tx, mesh, abstract, init_fn, wrapped[0]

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
  step = wrapped[0]

  probe = step.probes

  def pure(s, key, ends):  # the bare step's time (key wall_s / cpu_s) for step index s
    same = [probe[e][key] for e in ends if probe[e]["phase"] == phase_of(s)]
    if not same:
      nearest = min((e for e in probe if probe[e]["phase"] == phase_of(s)), key=lambda e: abs(e - s))
      same = [probe[nearest][key]]
    return sum(same) / len(same)

  median_probe = {ph: statistics.median(r["wall_s"] for r in probe.values() if r["phase"] == ph)
                  for ph in {r["phase"] for r in probe.values()}}

  windows = []
  for a, b in zip(probes[:-1], probes[1:]):
    events = [e for e, every in (("checkpoint", cfg.checkpoint_every), ("figure", cfg.figure_every))
              if every and any(s % every == 0 for s in range(a + 1, b + 1))]
    windows.append({
        "steps": [a, b], "events": events,
        "loop_s": step.calls[b] - probe[a]["resume_s"],
        "loop_cpu_s": step.cpu[b] - probe[a]["resume_cpu_s"],
        "minflt_per_step": (step.faults[b] - probe[a]["resume_minflt"]) / (b - a),
        "pure_s": sum(pure(s, "wall_s", (a, b)) for s in range(a, b)),
        "pure_cpu_s": sum(pure(s, "cpu_s", (a, b)) for s in range(a, b)),
        "steal_s": None if probe[a]["steal_s"] is None else probe[b]["steal_s"] - probe[a]["steal_s"],
        "threads_cpu_s": {k: v - probe[a]["resume_threads_cpu_s"][k]
                          for k, v in probe[b]["threads_cpu_s"].items()}})

  def total(key, ws):
    return sum(w[key] for w in ws)

  plain = [w for w in windows if not w["events"]]
  efficiencies = [w["pure_s"] / w["loop_s"] for w in windows]
  loop_s, pure_s = total("loop_s", windows), total("pure_s", windows)
  n = probes[-1] - probes[0]
  n_align = sum(alpha_positive(s) for s in range(probes[0], probes[-1]))
  return {
      "batch_size": cfg.batch_size, "data": root, "data_source": how,
      "window_steps": [probes[0], probes[-1]], "window_phases": {"mae": n - n_align, "align": n_align},
      "checkpoint_every": cfg.checkpoint_every, "log_every": cfg.log_every,
      "figure_every": cfg.figure_every, "probe_every": probe_every, "probe_repeats": probe_repeats,
      "probe_timing": "back to back (mean of probe_repeats steps, timed from the end of the step before them)",
      "probes": {str(c): {k: r[k] for k in ("phase", "wall_s", "cpu_s", "minflt", "timed_threads_cpu_s")}
                 for c, r in probe.items()},
      "loop_s_per_step": loop_s / n, "loop_samples_per_s": cfg.batch_size * n / loop_s,
      "pure_s_per_step_mix": pure_s / n, "pure_samples_per_s_mix": cfg.batch_size * n / pure_s,
      "loop_efficiency": pure_s / loop_s, "loop_overhead_frac": 1.0 - pure_s / loop_s,
      "loop_efficiency_cpu_time": total("pure_cpu_s", windows) / total("loop_cpu_s", windows),
      # The same with one reference for the whole run: the median probe of each phase.
      "loop_efficiency_median_reference": sum(median_probe[phase_of(s)]
                                              for s in range(probes[0], probes[-1])) / loop_s,
      # The spread of the windows' own efficiencies: the run's precision (windows that share a
      # probe are not independent, so their standard error is a lower bound of the run's).
      "window_efficiencies": efficiencies,
      "window_efficiency_sd": statistics.stdev(efficiencies) if len(efficiencies) > 1 else None,
      "plain_windows_efficiency": total("pure_s", plain) / total("loop_s", plain) if plain else None,
      "plain_windows_efficiency_cpu_time": (total("pure_cpu_s", plain) / total("loop_cpu_s", plain)
                                            if plain else None),
      "event_windows_extra_s": {"+".join(w["events"]): w["loop_s"] - w["pure_s"] for w in windows
                                if w["events"]},
      "windows": windows,
      "startup_to_first_step_s": step.calls[0] - t_start, "train_total_s": t_end - t_start,
      "devices": jax.device_count(),
  }


def _define_flags():
  """Command-line flags (defined only when run as a program)."""
  config_flags.DEFINE_config_file("config", "experiments/configs/htt_cpu.py", "run config whose loop is timed",
                                  lock_config=True)
  flags.DEFINE_integer("steps", 280, "loop steps (config.total_steps is set to this)")
  flags.DEFINE_integer("skip", 20, "steps left out of the window (compilation, warm-up)")
  flags.DEFINE_integer("probe_every", 25, "steps between in-run timings of the bare step")
  flags.DEFINE_integer("probe_repeats", 20, "bare steps timed back to back per probe (>= 1)")
  flags.DEFINE_string("data_root", "", "HPT store (default: cached small, else a fresh tiny)")
  flags.DEFINE_string("workdir", "", "trainer workdir (default: a temporary folder)")
  flags.DEFINE_bool("json", False, "print only the JSON result")
  flags.DEFINE_string("out", "", "also write the JSON here (atomically)")


def main(_):
  from experiments.runtime import allocator
  from experiments.runtime.files import write_json_atomic

  f = flags.FLAGS
  load = round(os.getloadavg()[0], 2)
  res = {"config": config_flags.get_config_filename(f["config"]), "overrides": sys.argv[1:],
         "load_avg_1min_before": load, "host_allocator": allocator.loaded()}
  res.update(measure(f.config, steps=f.steps, skip=f.skip, probe_every=f.probe_every,
                     probe_repeats=f.probe_repeats, data_root=f.data_root, workdir=f.workdir))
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
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  _define_flags()
  app.run(main)
