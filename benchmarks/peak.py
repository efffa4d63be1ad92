"""The machine's measured matmul peak through XLA, in GFLOP/s (the denominator of MFU).

Usage:
  python -m benchmarks.peak                     # float32 (+ bfloat16), square sizes, JSON
  python -m benchmarks.peak --dtypes float32 --sizes 1024,2048 --repeats 10

For each dtype and size n, one jitted [n, n] @ [n, n] matmul (2 n^3 FLOPs) is timed over
`--repeats` calls after a warm-up; the peak is the best median over sizes. The result also
lists the model-shaped matmuls of the step (tokens x 192 @ 192 x 768 and back), whose rate is
the realistic ceiling for a D = 192 model and explains part of the gap between MFU and 100 %.
bfloat16 is measured where the backend has native support (GPU/TPU, or a CPU that reports
AVX512-BF16/AMX); on other CPUs XLA emulates it and the number would mislead, so it is skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

# (m, k, n) of the step's dominant matmuls at D = 192, MLP ratio 4: qkv / fc1 / fc2 shapes.
MODEL_SHAPES = ((8192, 192, 768), (8192, 768, 192), (8192, 192, 576))


def _cpu_flags() -> set[str]:
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("flags"):
          return set(line.split(":", 1)[1].split())
  except OSError:
    pass
  return set()


def bf16_supported() -> bool:
  """True where bfloat16 matmuls run natively (accelerators, or CPUs with AVX512-BF16/AMX)."""
  if jax.default_backend() != "cpu":
    return True
  return bool(_cpu_flags() & {"avx512_bf16", "amx_bf16"})


def time_matmul(m: int, k: int, n: int, dtype, repeats: int = 10, warmup: int = 2) -> dict:
  """Median seconds and GFLOP/s of a jitted [m, k] @ [k, n] in `dtype` (float32 accumulation
  on accelerators is XLA's default for bfloat16 dots)."""
  ka, kb = jax.random.split(jax.random.key(0))
  a = jax.random.normal(ka, (m, k), jnp.float32).astype(dtype)
  b = jax.random.normal(kb, (k, n), jnp.float32).astype(dtype)
  f = jax.jit(lambda x, y: x @ y)
  for _ in range(warmup):
    f(a, b).block_until_ready()
  times = []
  cpu0 = time.process_time()
  for _ in range(repeats):
    t0 = time.perf_counter()
    f(a, b).block_until_ready()
    times.append(time.perf_counter() - t0)
  cpu_s = (time.process_time() - cpu0) / repeats
  sec = statistics.median(times)
  flop = 2.0 * m * k * n
  return {"m": m, "k": k, "n": n, "dtype": jnp.dtype(dtype).name, "median_s": sec,
          "gflops": flop / sec / 1e9, "cpu_s": cpu_s, "gflops_per_cpu_s": flop / cpu_s / 1e9}


def measure(dtypes=("float32", "bfloat16"), sizes=(512, 1024, 2048), repeats: int = 10,
            model_shapes: bool = True) -> dict:
  """Peak GFLOP/s per dtype (best median over square sizes) plus every timing.

  Returns {"peak_gflops": {dtype: float}, "model_shape_gflops": {dtype: float},
  "peak_gflops_per_cpu_s": {dtype: float}, "runs": [...], "load_avg_1min": float, ...}.
  gflops_per_cpu_s divides by the process's CPU seconds (all threads) instead of wall time: on a
  CPU shared with other jobs it stays near the machine's rate per busy core while wall-time
  rates drop with the load.
  """
  out = {"backend": jax.default_backend(), "device_kind": jax.devices()[0].device_kind,
         "devices": jax.device_count(), "load_avg_1min": round(os.getloadavg()[0], 2),
         "peak_gflops": {}, "peak_gflops_per_cpu_s": {}, "model_shape_gflops": {}, "skipped": {},
         "runs": []}
  for dtype in dtypes:
    if dtype == "bfloat16" and not bf16_supported():
      out["skipped"][dtype] = "no native bfloat16 matmul on this CPU (XLA would emulate it)"
      continue
    runs = [time_matmul(n, n, n, dtype, repeats) for n in sizes]
    out["peak_gflops"][dtype] = max(r["gflops"] for r in runs)
    out["peak_gflops_per_cpu_s"][dtype] = max(r["gflops_per_cpu_s"] for r in runs)
    if model_shapes:
      shaped = [time_matmul(m, k, n, dtype, repeats) for m, k, n in MODEL_SHAPES]
      runs += shaped
      out["model_shape_gflops"][dtype] = statistics.mean(r["gflops"] for r in shaped)
    out["runs"] += runs
  return out


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--dtypes", default="float32,bfloat16",
                      help="comma-separated dtypes (bfloat16 skipped on CPUs without native support)")
  parser.add_argument("--sizes", default="512,1024,2048", help="square matmul sides")
  parser.add_argument("--repeats", type=int, default=10, help="timed calls per matmul (median taken after 2 warm-ups)")
  parser.add_argument("--no_model_shapes", action="store_true", help="skip the step's model-shaped matmuls")
  args = parser.parse_args(argv)
  result = measure(tuple(args.dtypes.split(",")), tuple(int(s) for s in args.sizes.split(",")),
                   args.repeats, model_shapes=not args.no_model_shapes)
  result["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
  result["xla_flags"] = os.environ.get("XLA_FLAGS", "")
  print(json.dumps(result, indent=1))
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  sys.exit(main())
