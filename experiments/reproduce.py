"""Reproduce the paper's tables on an HPT store: pretrain MAE and HTT, probe every method, sensor
and task, evaluate the unseen sensor, check each claim.

  python -m experiments.reproduce --data ~/.cache/htt_jax/hpt-sim-small-seed0 --out runs/reproduce_cpu --scale cpu
  python -m experiments.reproduce --data DATA --out OUT --scale paper          # a GPU run

Writes OUT/tables.md, OUT/claims.md, OUT/results.json (and OUT/pretrain, OUT/probes, OUT/backbones).
Rerunning resumes: finished backbones and probes are kept. --mae_backbone/--htt_backbone reuse
backbones pretrained elsewhere instead of pretraining.
"""

import os

from absl import flags

flags.DEFINE_string("data", None, "HPT store directory (e.g. the simulator's small preset)", required=True)
flags.DEFINE_string("out", None, "output directory", required=True)
flags.DEFINE_enum("scale", "cpu", ["cpu", "paper", "tiny"],
                  "compute budget (tiny: a smoke test; experiments.evaluation.reproduce.run.SCALES)")
flags.DEFINE_list("sensors", ["xela", "tac02", "dtact9", "gsmini"], "sensors to probe")
flags.DEFINE_list("tasks", ["classification", "force", "slip"], "tasks to probe")
flags.DEFINE_string("mae_backbone", None, "use this MAE backbone instead of pretraining one")
flags.DEFINE_string("htt_backbone", None, "use this HTT backbone instead of pretraining one")
flags.DEFINE_bool("unseen", True, "evaluate the held-out sensor (zero-shot and adaptation)")
flags.DEFINE_list("policy_tasks", [], "closed-loop tasks for the Q4 policy table (experiments.policy), e.g. "
                  "lift,align; default none")


def main(argv):
  del argv
  f = flags.FLAGS
  from experiments.runtime import console
  console.configure("reproduce", os.path.join(f.out, "logs"))
  from experiments.evaluation.reproduce import run as reproduce
  given = {k: v for k, v in (("MAE", f.mae_backbone), ("HTT", f.htt_backbone)) if v}
  reproduce.reproduce(f.data, f.out, f.scale, sensors=tuple(f.sensors), tasks=tuple(f.tasks),
                      backbone_dirs=given, unseen=f.unseen, policy_tasks=tuple(f.policy_tasks))


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  from experiments.runtime import console
  console.run(main)
