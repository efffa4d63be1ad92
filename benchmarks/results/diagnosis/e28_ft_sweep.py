"""Issue 18 axis (d), E28: finetuning (classification) of one backbone or Scratch under one changed
knob at a time; base = SCALES["cpu"].probe_config("finetune", optical=True, task="classification").

  python benchmarks/results/diagnosis/e28_ft_sweep.py BACKBONE|scratch DATA SENSOR OUT \
      base lr=3e-4 augment=none lr=3e-4,augment=none
"""
import dataclasses
import json
import sys
import time
from pathlib import Path

from experiments.evaluation.probe import run as probes
from experiments.evaluation.reproduce.run import SCALES

backbone, data, sensor, out = sys.argv[1], sys.argv[2], sys.argv[3], Path(sys.argv[4])
variants = sys.argv[5:]
base = SCALES["cpu"].probe_config("finetune", optical=True, task="classification")
for v in variants:
  changes = dict(kv.split("=") for kv in v.split(",")) if v != "base" else {}
  typed = {k: type(getattr(base, k))(val) for k, val in changes.items()}
  cfg = dataclasses.replace(base, **typed)
  t = time.perf_counter()
  tag = "scratch" if backbone == "scratch" else Path(backbone).parent.name
  r = probes.run_probe(backbone, data, "classification", sensor, "finetune", [0, 1, 2],
                       out / f"{sensor}_{tag}_{v}", cfg=cfg, log=None)
  accs = [s["accuracy"] for s in r["per_seed"]]
  print(json.dumps({"sensor": sensor, "backbone": backbone, "variant": v,
                    "cfg": dataclasses.asdict(cfg), "accuracy": accs,
                    "seconds": round(time.perf_counter() - t, 1)}), flush=True)
