r"""Pretrain HTT.

  python -m experiments.pretrain --config experiments/configs/htt_cpu.py --workdir runs/cpu
  python -m experiments.pretrain --config experiments/configs/htt_tiny.py --workdir /tmp/t \
      --config.total_steps=20 --config.data.root=/path/to/hpt_store

Multi-process (one process per host, or several on one machine over loopback):
  python -m experiments.pretrain ... --coordinator 127.0.0.1:1234 --num_processes 2 --process_id 0
"""

import os
import sys
import traceback

from absl import flags
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", "experiments/configs/htt_cpu.py", "run config", lock_config=True)
flags.DEFINE_string("workdir", "runs/htt_cpu", "checkpoints, metrics, figures and the backbone go here")
flags.DEFINE_string("coordinator", "", "host:port of process 0 for jax.distributed (multi-process)")
flags.DEFINE_integer("num_processes", 1, "number of processes (multi-process runs)")
flags.DEFINE_integer("process_id", 0, "this process's index (multi-process runs)")
flags.DEFINE_integer("heartbeat_timeout_s", 60, "multi-process: a lost peer ends the run after this long")


def main(argv):
  del argv
  f = flags.FLAGS
  from experiments.runtime import console
  console.configure("pretrain", os.path.join(f.workdir, "logs"))
  import jax

  if f.coordinator:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f.coordinator, num_processes=f.num_processes,
                               process_id=f.process_id,
                               heartbeat_timeout_seconds=f.heartbeat_timeout_s)
  from experiments.training import trainer
  if f.num_processes == 1:
    trainer.train(f.config, f.workdir)
    return
  try:
    trainer.train(f.config, f.workdir)
  except Exception as e:  # pylint: disable=broad-except
    # A dead peer surfaces here as a failed collective. Exit at once: jax.distributed's shutdown
    # barrier would otherwise wait for the dead process until the heartbeat timeout and abort.
    traceback.print_exc()
    print(f"process {f.process_id} of {f.num_processes}: training stopped ({type(e).__name__}: "
          f"{str(e).splitlines()[0] if str(e) else ''}). If another process died, see its log; "
          f"restart all {f.num_processes} processes and the run resumes from its last complete "
          f"checkpoint.", file=sys.stderr, flush=True)
    os._exit(1)


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc
  use_tcmalloc()  # where the machine has it (experiments/runtime/allocator.py)
  from experiments.runtime import console
  console.run(main)
