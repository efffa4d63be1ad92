r"""Probe a backbone (or Scratch) on one downstream task and sensor.

  python -m experiments.probe --backbone runs/htt_cpu/backbone --data ~/.cache/htt_jax/hpt-sim-small-seed0 \
      --task classification --sensor gsmini --mode linear --seeds 3 --out results/probe_gsmini_cls
  python -m experiments.probe --backbone scratch --data DATA --task slip --sensor xela \
      --mode finetune --seeds 3 --out /tmp/scratch_xela_slip --class_balance weights
  python -m experiments.probe --backbone runs/htt_cpu/backbone --data DATA --task classification \
      --sensor gsmini --protocol cpu --augment_grid none,dihedral --lr_grid 1e-4,3e-4 --out OUT

Writes OUT/result.json, OUT/result.md and pictures (confusion.png or force_scatter.png).
"""

import os

from absl import flags

flags.DEFINE_string("backbone", None, "exported backbone directory, or 'scratch'", required=True)
flags.DEFINE_string("data", None, "HPT store directory", required=True)
flags.DEFINE_enum("task", None, ["classification", "force", "slip"], "downstream task", required=True)
flags.DEFINE_string("sensor", None, "sensor name, e.g. gsmini", required=True)
flags.DEFINE_enum("mode", "finetune", ["linear", "finetune"],
                  "linear: frozen backbone + linear head; finetune: E_i + T + MLP head (paper)")
flags.DEFINE_integer("seeds", 3, "number of seeds (0 .. seeds-1)")
flags.DEFINE_string("out", None, "output directory", required=True)
flags.DEFINE_integer("steps", None, "optimiser steps (default: 1000 linear, 300 finetune)")
flags.DEFINE_integer("batch_size", None, "windows per step (default: 256 linear, 32 finetune)")
flags.DEFINE_float("lr", None, "peak learning rate (default: 3e-3 linear, 2e-4 finetune)")
flags.DEFINE_enum("class_balance", None, ["none", "weights", "sampling"],
                  "imbalanced classes (slip): inverse-frequency loss weights or balanced sampling "
                  "(default none)")
flags.DEFINE_enum("augment", None, ["none", "dihedral"],
                  "finetune: 'dihedral' shows each classification/slip training window under a random "
                  "flip or quarter turn (gel image; square taxel grid with its vectors; force never; "
                  "default none)")
flags.DEFINE_enum("pool", None, ["mean", "meanstd"],
                  "what the head reads: the mean over tokens (paper), or the mean and standard deviation "
                  "over tokens concatenated (default mean)")
flags.DEFINE_list("augment_grid", None,
                  "finetune: augmentations to select from on the validation fold, e.g. none,dihedral "
                  "(with --lr_grid: every pair; the first seed trains each, all seeds run the best)")
flags.DEFINE_list("lr_grid", None, "finetune: peak learning rates to select from on the validation "
                  "fold, e.g. 1e-4,3e-4")


def _numbers(values) -> bool:
  try:
    return values is None or all(float(v) > 0 for v in values)
  except ValueError:
    return False


flags.register_validator("lr_grid", _numbers, "--lr_grid takes positive numbers separated by commas, "
                         "e.g. 1e-4,3e-4")
flags.DEFINE_enum("protocol", None, ["cpu", "paper", "tiny"],
                  "start from `experiments.reproduce --scale PROTOCOL`'s probe settings for this mode, "
                  "task and sensor (LP-FT head, warm-up, weight decay, ...); the flags above that are "
                  "given replace theirs")
flags.DEFINE_string("scratch_config", "experiments/configs/htt_cpu.py",
                    "architecture of --backbone scratch (a config file's `model` section)")
flags.DEFINE_string("name", None, "method name in the outputs (default: backbone dir name / Scratch)")


def main(argv):
  del argv
  f = flags.FLAGS
  from experiments.runtime import console
  console.configure("probe", os.path.join(f.out, "logs"))
  from experiments.evaluation.probe import run as probes
  optical = False
  if f.protocol:
    from data_pipelines.store import hpt_store
    specs = hpt_store.open_dataset(f.data).sensor_specs
    optical = f.sensor in specs and specs[f.sensor].is_optical  # run_probe names a missing sensor
  cfg = probes.protocol_config(f.protocol, f.mode, f.task, optical, steps=f.steps,
                               batch_size=f.batch_size, lr=f.lr, class_balance=f.class_balance,
                               augment=f.augment, pool=f.pool,
                               augment_grid=tuple(f.augment_grid) if f.augment_grid else None,
                               lr_grid=tuple(map(float, f.lr_grid)) if f.lr_grid else None)
  probes.run_probe(f.backbone, f.data, f.task, f.sensor, f.mode, list(range(f.seeds)), f.out,
                   cfg=cfg, scratch_config=f.scratch_config, method_name=f.name)


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  from experiments.runtime import console
  console.run(main)
