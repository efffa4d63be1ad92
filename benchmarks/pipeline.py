"""Throughput of the Grain pretraining pipeline alone (no train step), printed as JSON.

Usage:
  python -m benchmarks.pipeline                      # CPU default and paper shapes, 0 and 2 workers
  python -m benchmarks.pipeline --presets cpu --workers 0,2 --batches 40
  python -m benchmarks.pipeline --dataset DIR        # an existing HPT store instead of synthetic data

Without --dataset it writes a synthetic store of pairs A (xela + dtact9) and B (tac02 + gsmini)
through `hpt_store.write_shard` into a temporary folder, with optical frames at the size the
preset's simulator data has (HPT-sim "small": 96 x 128 for the CPU default; "large": 240 x 320
for the paper), gel-like images (smooth shading, a moving contact blob, sensor noise) so
compression and decoding cost what real frames cost. Files are read through the page
cache, as on a machine whose dataset fits in memory.

Reported per (preset, workers): batches/s, paired samples/s and CPU milliseconds of this process
per batch over --batches batches after --warmup batches (worker start-up and first reads
excluded; `warmup_s` is their time, which includes the reader's one-time fill of its stream
cache, see `data_pipelines.pipeline.STREAM_CACHE_BYTES`; --cache_mib 0 reads every window from the
store).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from data_pipelines import pipeline
from data_pipelines.store import hpt_store
from data_pipelines.store.episode import Episode
from experiments.runtime import allocator
from htt_jax import sensors

# preset -> (global batch in paired samples, optical image_size, buffered batches per process,
#            stored optical frame (H, W) of the simulator preset that config trains on)
PRESETS = {
    "cpu": (64, 64, 4, (96, 128)),  # experiments/configs/htt_cpu.py as it was to session 17 (64 px)
    "paper": (256, 224, 2, (240, 320)),  # htt_paper.py (appendix: 256 paired, 224 px), "large"
    "cpu-at-240x320": (64, 64, 4, (240, 320)),  # CPU-default model fed full-size frames
}


def _optical(n, hw, rng):
  h, w = hw
  yy, xx = np.mgrid[:h, :w].astype(np.float32)
  shade = 110 + 40 * (yy / h) + 20 * (xx / w) + rng.uniform(-10, 10, 3)[:, None, None]
  frames = np.empty((n, h, w, 3), np.uint8)
  for k in range(n):
    cy, cx = h * (0.5 + 0.2 * np.sin(0.2 * k)), w * (0.5 + 0.2 * np.cos(0.15 * k))
    blob = 70 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (0.02 * h * w))
    img = shade + blob[None] + rng.normal(0, 2, (3, h, w))
    frames[k] = np.clip(img, 0, 255).astype(np.uint8).transpose(1, 2, 0)
  return frames, frames[0].copy()


def _taxel(n, c, rate, rng):
  t = np.arange(n) / rate
  x = np.sin(2 * np.pi * rng.uniform(0.5, 3, c) * t[:, None]) + 0.02 * rng.standard_normal((n, c))
  return x.astype(np.float32), np.zeros(c, np.float32)


def synthetic_episodes(count, seconds, stored_hw, seed=0):
  """Paired pretraining episodes alternating pair A and pair B (a generator)."""
  rng = np.random.default_rng(seed)
  for i in range(count):
    pair = sensors.PAIRS[i % 2]
    frames, stamps, refs = {}, {}, {}
    for s in pair:
      spec = sensors.get(s)
      n = int(round(seconds * spec.rate_hz))
      stamps[s] = np.arange(n) / spec.rate_hz
      if spec.is_optical:
        frames[s], refs[s] = _optical(n, stored_hw, rng)
      else:
        frames[s], refs[s] = _taxel(n, spec.channels, spec.rate_hz, rng)
    starts = np.arange(0.0, seconds - sensors.WINDOW_SECONDS + 1e-9, 0.1)
    yield Episode(episode_id=f"pretrain/{i:05d}", split="pretrain", fold="train", sensors=pair,
                  frames=frames, timestamps=stamps, reference=refs, window_starts=starts)


def build_synthetic(root, episodes, seconds, stored_hw):
  t0 = time.perf_counter()
  hpt_store.write_shard(root, "bench-0", synthetic_episodes(episodes, seconds, stored_hw))
  hpt_store.finalize_dataset(root, pairs=sensors.PAIRS, provenance={"source": "benchmarks/pipeline.py"})
  return time.perf_counter() - t0


def measure(root, preset, workers, batches, warmup, read_threads, cache_bytes):
  batch_size, image_size, prefetch, _ = PRESETS[preset]
  ds = pipeline.pretrain_dataset(root, pairs=sensors.PAIRS, batch_size=batch_size,
                                 image_size=image_size, seed=0, worker_count=workers,
                                 read_threads=read_threads, prefetch=prefetch,
                                 cache_bytes=cache_bytes)
  it = iter(ds)
  try:
    t0 = time.perf_counter()
    for _ in range(warmup):
      next(it)
    warmup_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(batches):
      batch = next(it)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
  finally:
    it.close()
  shapes = {p: {s: list(v.shape) for s, v in g.items()} for p, g in batch.items()}
  del batch
  return {"preset": preset, "workers": workers, "read_threads": read_threads,
          "cache_bytes": cache_bytes, "batch_size": batch_size, "image_size": image_size, "batches": batches,
          "batches_per_s": round(batches / dt, 3), "samples_per_s": round(batches * batch_size / dt, 1),
          # CPU seconds of this process per batch (all its threads; worker processes not counted):
          # what the input costs a training step that shares the cores with it.
          "cpu_ms_per_batch": round(cpu / batches * 1e3, 2),
          # the warm-up batches, including the reader's one-time fill of its stream cache
          "warmup_batches": warmup, "warmup_s": round(warmup_s, 2),
          "shapes": shapes}


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--dataset", default="", help="existing HPT store (default: synthetic)")
  parser.add_argument("--presets", default="cpu,paper", help=f"comma-separated presets ({', '.join(PRESETS)})")
  parser.add_argument("--workers", default="0,2",
                      help="comma-separated grain worker process counts (0: read in this process)")
  parser.add_argument("--read_threads", type=int, default=2, help="grain read threads per process")
  parser.add_argument("--batches", type=int, default=30, help="timed batches (paper: a third)")
  parser.add_argument("--warmup", type=int, default=3, help="untimed batches first (worker start-up, cache fill)")
  parser.add_argument("--cache_mib", type=int, default=pipeline.STREAM_CACHE_BYTES // 2**20,
                      help="the reader's stream cache per process (0: read every window)")
  parser.add_argument("--episodes", type=int, default=24, help="synthetic episodes (half per pair)")
  parser.add_argument("--seconds", type=float, default=3.0, help="synthetic episode length")
  args = parser.parse_args(argv)
  pipeline._ensure_absl_flags()  # pylint: disable=protected-access
  results, datasets = [], {}
  with tempfile.TemporaryDirectory(prefix="hpt-bench-") as tmp:
    for preset in args.presets.split(","):
      hw = PRESETS[preset][3]
      root = args.dataset
      if not root:
        root = os.path.join(tmp, "x".join(map(str, hw)))
        if root not in datasets:
          datasets[root] = {"stored_hw": list(hw), "write_s": round(
              build_synthetic(root, args.episodes, args.seconds, hw), 2)}
      for workers in (int(w) for w in args.workers.split(",")):
        n = args.batches if preset.startswith("cpu") else max(3, args.batches // 3)
        load = os.getloadavg()[0]
        results.append({**measure(root, preset, workers, n, args.warmup, args.read_threads,
                                args.cache_mib * 2**20),
                        "stored_hw": list(hpt_store.open_dataset(root).frame_shapes["gsmini"][:2]),
                        "load_avg_1min_before": round(load, 2)})
        print(json.dumps(results[-1]), file=sys.stderr, flush=True)
  info = {"dataset": args.dataset or "synthetic", "synthetic": list(datasets.values()),
          "cpu_count": os.cpu_count(), "host_allocator": allocator.loaded()}
  print(json.dumps({"info": info, "results": results}, indent=1))


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  main()
