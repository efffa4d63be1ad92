r"""A picture and numbers for the shared latent space: PCA of pooled embeddings, cross-sensor retrieval.

  python -m experiments.inspect --backbone runs/htt_cpu --data ~/.cache/htt_jax/hpt-sim-small-seed0 \
      --out results/inspect_htt_cpu
  python -m experiments.inspect --backbone runs/htt_cpu/backbone --data DATA --out OUT --windows 128

--backbone is a pretraining workdir (the predictors P_ij are scored too) or an exported backbone
(pooled retrieval only). Writes OUT/embeddings.png, OUT/inspect.json and OUT/inspect.md.
"""

import os
import sys

from absl import app, flags

flags.DEFINE_string("backbone", None, "pretraining workdir or exported backbone directory", required=True)
flags.DEFINE_string("data", None, "HPT store directory (its classification test fold is used)", required=True)
flags.DEFINE_string("out", None, "output directory", required=True)
flags.DEFINE_integer("windows", 256, "paired windows per sensor pair, at most")
flags.DEFINE_integer("seed", 0, "seed of the window choice, blocks, masks and random weights")


def main(argv):
  del argv
  f = flags.FLAGS
  from experiments.runtime import console
  console.configure("inspect", os.path.join(f.out, "logs"))
  from experiments.evaluation import inspect
  try:
    inspect.run_inspect(f.backbone, f.data, f.out, windows=f.windows, seed=f.seed)
  except (ValueError, FileNotFoundError) as e:
    sys.exit(f"inspect: {e}")


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  app.run(main)
