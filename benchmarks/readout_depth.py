"""At which depth does a backbone hold what a task needs? Closed-form probes of every layer's tokens,
pretrained backbones beside random weights; prints JSON.

  python -m benchmarks.readout_depth --data DIR --backbones DIR [DIR ...] [--random_inits 3]
      [--sensors xela,gsmini] [--tasks classification,force] [--out F.json]

Depths (`benchmarks.readout.depth_tokens`): `embed` (the encoder's linear patch projection
alone), `enc` (the encoder's output), `t0` .. `t{depth-1}` (each trunk block's output) and
`final` (after the trunk's layer norm: what the probes read); each pooled over tokens as `mean`
and `meanstd` (mean and standard deviation).
Probes: a ridge on standardised features with lambda chosen on the val fold, regression for
force (3-D MAE, N), one-hot for classification (top-1 %). Deterministic and fast, so dozens of
feature sets can be screened; `benchmarks.readout` runs the project's validated linear probe.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time

import jax
import numpy as np

from benchmarks.readout import batched, depth_tokens, fit_ridge, ridge_classify
from experiments.evaluation.probe import metrics as probe_metrics
from experiments.evaluation.probe import run as probes
from experiments.evaluation.probe.train import pool_tokens
from experiments.evaluation.reproduce.run import TaskCache
from experiments.runtime.files import write_json_atomic
from htt_jax.backbone import load_backbone
from htt_jax.encode import sensor_params, single_sensor_model
from htt_jax.model.htt import HTT


@functools.lru_cache(maxsize=8)
def _depth_fn(model: HTT, sensor: str):
  def fn(params, x):
    out = {}
    for depth, t in depth_tokens(model, params, sensor, x).items():
      out[f"{depth}/mean"] = t.mean(1)
      out[f"{depth}/meanstd"] = pool_tokens(t, "meanstd")
    return out
  return jax.jit(fn)


def depth_features(model: HTT, params, sensor: str, x: np.ndarray, batch: int = 128) -> dict[str, np.ndarray]:
  """{"<depth>/<pool>": [n, F]} for model-ready windows x."""
  return batched(_depth_fn(single_sensor_model(model, sensor), sensor), sensor_params(params, sensor), x, batch)


def probe(task: str, feats: dict[str, np.ndarray], data) -> float:
  """Test-fold headline metric of a ridge fitted on train, lambda on val."""
  if task == "force":
    pred, _ = fit_ridge(feats["train"], data.train.y, feats["val"], data.val.y, feats["test"])
    return float(probe_metrics.force_metrics(data.test.y, pred)["mae_3d"])
  n = int(max(data.train.y.max(), data.val.y.max(), data.test.y.max())) + 1
  pred, _ = ridge_classify(feats["train"], data.train.y, feats["val"], data.val.y, feats["test"], n)
  return float(np.mean(pred == data.test.y) * 100)


def run(data_dir, backbone_dirs, sensors, tasks, random_inits: int = 3, log=print) -> dict:
  """{"task/sensor": {"<depth>/<pool>": {net: metric}}}, net = a backbone's path or random<i>."""
  bbs = {str(d): load_backbone(d) for d in backbone_dirs}
  ref = next(iter(bbs.values()))
  out = {"data": str(data_dir), "backbones": list(bbs), "random_inits": random_inits, "results": {}}
  for sensor in sensors:
    spec = ref.model.spec(sensor)
    nets = [(name, bb.model, bb.params, bb.norm_stats[sensor]) for name, bb in bbs.items()]
    nets += [(f"random{i}", ref.model, probes.scratch_params(probes.scratch_model(ref.model.config, spec), i),
              ref.norm_stats[sensor]) for i in range(random_inits)]
    for task in tasks:
      t0 = time.perf_counter()
      cell = out["results"].setdefault(f"{task}/{sensor}", {})
      cache = TaskCache(data_dir, task, sensor, ref.model.config.image_size, log)  # read once per normalisation
      for name, model, params, stats in nets:
        data = cache.get(stats)
        if data.val is None:
          raise ValueError(f"{task}/{sensor}: the ridge picks lambda on the val fold, and {data_dir} has none")
        feats = {k: depth_features(model, params, sensor, getattr(data, k).x) for k in ("train", "val", "test")}
        for key in feats["train"]:
          cell.setdefault(key, {})[name] = probe(task, {k: v[key] for k, v in feats.items()}, data)
      log(f"{task}/{sensor} ({time.perf_counter() - t0:.0f} s)")
  return out


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m benchmarks.readout_depth", description=__doc__.split("\n\n")[0])
  ap.add_argument("--data", required=True, help="HPT store with the task splits")
  ap.add_argument("--backbones", nargs="+", required=True, help="exported backbone directories (same architecture)")
  ap.add_argument("--random_inits", type=int, default=3, help="random-weight initialisations, seeds 0..N-1")
  ap.add_argument("--sensors", default="xela,tac02,dtact9,gsmini", help="comma-separated sensors")
  ap.add_argument("--tasks", default="classification,force", help="comma-separated tasks (with a val fold)")
  ap.add_argument("--out", default=None, help="also write the JSON here")
  args = ap.parse_args(argv)
  res = run(args.data, args.backbones, args.sensors.split(","), args.tasks.split(","), args.random_inits,
            log=lambda s: print(s, file=sys.stderr, flush=True))
  print(json.dumps(res, indent=1))
  if args.out:
    write_json_atomic(args.out, res)
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc

  use_tcmalloc()
  sys.exit(main())
