"""Export the backbone (encoders + trunk) of a pretraining workdir's latest checkpoint.

  python -m experiments.export --workdir runs/htt_cpu     # writes runs/htt_cpu/backbone
"""

import os

from absl import flags

flags.DEFINE_string("workdir", None, "a pretraining workdir", required=True)


def main(argv):
  del argv
  from experiments.runtime import console
  console.configure("export", os.path.join(flags.FLAGS.workdir, "logs"))
  from experiments.training import trainer
  print(trainer.export_from_workdir(flags.FLAGS.workdir))


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  from experiments.runtime import console
  console.run(main)
