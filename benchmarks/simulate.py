"""HPT-sim throughput; prints JSON.

  python -m benchmarks.simulate [--preset small] [--workers N] [--skip-generate]

Two measurements:
  * `render`: each sensor model alone, in this process with one XLA thread (what one simulator
    worker gets): frames/s of the sensor output stage for a 4-s force-rig episode (the contact
    mechanics are timed separately as `physics_steps_per_s`);
  * `generate`: the whole preset through the store with the worker pool: wall seconds,
    episodes/s, windows/s (all splits) and stored frames/s per sensor.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def render_throughput(shape: tuple[int, int], repeats: int = 3) -> dict:
  """Frames/s of each sensor model's output stage, and of the contact physics, single-threaded."""
  from data_pipelines.sim import optical as sim_optical
  sim_optical.configure_worker_jax(1)
  import numpy as np

  from data_pipelines.sim import episodes as sim_episodes
  from data_pipelines.sim import motions as sim_motions
  from data_pipelines.sim import objects as sim_objects
  from htt_jax import sensors as sensor_registry

  out = {}
  for name in ("gsmini", "gelsight", "dtact9", "xela", "tac02"):
    pad, fscale = sim_episodes.sensor_pad(name)
    probe = sim_objects.PROBES[0]
    rng = np.random.default_rng(0)
    t = sim_motions.sample_times(4.0, sim_episodes.WRENCH_RATE_HZ)
    track = sim_motions.force_rig_track(rng, t, pad_mm=(pad.width_mm, pad.height_mm))
    surface = sim_episodes.make_surface(probe.sides[0], rng, track, pad, 0.1)
    t0 = time.perf_counter()
    res = sim_episodes.simulate_side(pad, surface, track, fscale)
    physics = time.perf_counter() - t0
    sim_episodes.sensor_stream(name, shape, pad, surface, track, res, 4.0, rng)  # compile / warm up
    t0 = time.perf_counter()
    for _ in range(repeats):
      frames, _ = sim_episodes.sensor_stream(name, shape, pad, surface, track, res, 4.0, rng)
    dt = (time.perf_counter() - t0) / repeats
    spec = sensor_registry.get(name)
    out[name] = {"frames_per_s": round(len(frames) / dt, 1), "frame_shape": list(frames.shape[1:]),
                 "rate_hz": spec.rate_hz, "realtime_factor": round(len(frames) / dt / spec.rate_hz, 2),
                 "physics_steps_per_s": round(len(t) / physics, 1)}
  return out


def generate_throughput(preset: str, workers: int | None, seed: int) -> dict:
  from data_pipelines.sim import simulator
  from data_pipelines.store import hpt_store, validate
  with tempfile.TemporaryDirectory() as tmp:
    t0 = time.perf_counter()
    path = simulator.generate(Path(tmp) / preset, preset=preset, seed=seed, workers=workers, progress=False)
    wall = time.perf_counter() - t0
    m = hpt_store.read_manifest(path)
    t1 = time.perf_counter()
    problems = [str(p) for p in validate.validate(path) if p.error]
    validate_s = time.perf_counter() - t1
    size = sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
  counts = m["counts"]
  return {"preset": preset, "workers": m["provenance"]["workers"], "wall_s": round(wall, 1),
          "episodes": counts["episodes"], "windows": counts["windows"],
          "episodes_per_s": round(counts["episodes"] / wall, 2),
          "windows_per_s": round(counts["windows"] / wall, 1),
          "stored_frames_per_s": {s: round(n / wall, 1) for s, n in counts["frames"].items()},
          "frames": counts["frames"], "pair_windows": m["pair_windows"],
          "splits": {k: {"episodes": v["episodes"], "windows": v["windows"]} for k, v in m["splits"].items()},
          "slip_class_balance": m["provenance"]["slip_class_balance"],
          "optical_shape": m["provenance"]["optical_shape"], "dataset_mib": round(size / 2 ** 20, 1),
          "validator_errors": problems, "validate_s": round(validate_s, 1)}


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", default="small", help="HPT-sim preset (tiny, small, large)")
  ap.add_argument("--workers", type=int, default=None, help="generate: processes (default: all cores)")
  ap.add_argument("--seed", type=int, default=0, help="generate: simulator seed")
  ap.add_argument("--skip-generate", action="store_true", help="only the per-sensor render figures")
  args = ap.parse_args(argv)
  from data_pipelines.sim import simulator
  shape = simulator.PRESETS[args.preset].optical_shape
  result = {"cpu_count": os.cpu_count(), "load_avg_1m": round(os.getloadavg()[0], 2)}
  if not args.skip_generate:  # first, so its workers do not compete with the render timing
    result["generate"] = generate_throughput(args.preset, args.workers, args.seed)
  result["render"] = {"optical_shape": list(shape), **render_throughput(shape)}
  print(json.dumps(result, indent=1))
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  sys.exit(main())
