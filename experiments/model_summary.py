"""Parameter counts per module group and FLOPs of one step (analytic and XLA's own count).

  python -m experiments.model_summary --config experiments/configs/htt_paper.py --batch_size 2
"""

from __future__ import annotations

import json

from absl import flags
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", "experiments/configs/htt_paper.py", "run config to summarize",
                                lock_config=True)
flags.DEFINE_integer("batch_size", 0, "paired samples per step (0: the config's)")
flags.DEFINE_bool("run", True, "also compile and run one step on synthetic data")


def main(_):
  from experiments.runtime import console
  console.configure("model_summary")
  from experiments.training import model_summary

  cfg = flags.FLAGS.config
  if flags.FLAGS.batch_size:
    cfg.batch_size = flags.FLAGS.batch_size
  print(json.dumps(model_summary.summarize(cfg, run=flags.FLAGS.run), indent=2))


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  from experiments.runtime import console
  console.run(main)
