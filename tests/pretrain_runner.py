"""Runs `experiments.pretrain` in a subprocess for end-to-end tests.

`run(...)` returns the CompletedProcess; with `kill_after_checkpoint=k` the child SIGKILLs
itself as soon as its checkpoint at step k is completely written (a crash at the worst moment
that still leaves that checkpoint), which no clean-exit path can mask.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]

_CHILD = r"""
import os, signal, sys
from experiments.runtime import xla_options
xla_options.use_defaults()  # as the entry point does: the same XLA options, the same numbers
from experiments.training import checkpointing
k = int(os.environ["HTT_TEST_KILL_AFTER_CHECKPOINT"])
_save = checkpointing.Checkpointer.save
def save(self, step, *a, **kw):
  _save(self, step, *a, **kw)
  if step == k:
    self.wait()
    os.kill(os.getpid(), signal.SIGKILL)
checkpointing.Checkpointer.save = save
from absl import app
from experiments import pretrain
sys.argv = ["pretrain"] + sys.argv[1:]
app.run(pretrain.main)
"""


def tiny_args(workdir, data_root, *extra):
  return ["--config", str(REPO / "experiments/configs/htt_tiny.py"), "--workdir", str(workdir),
          f"--config.data.root={data_root}", "--config.figure_every=0", *extra]


def run(args, *, devices: int = 1, kill_after_checkpoint: int | None = None, timeout: int = 600,
        check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
  child_env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu", **(env or {}))
  child_env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
  if kill_after_checkpoint is None:
    cmd = [sys.executable, "-m", "experiments.pretrain", *args]
  else:
    child_env["HTT_TEST_KILL_AFTER_CHECKPOINT"] = str(kill_after_checkpoint)
    cmd = [sys.executable, "-c", _CHILD, *args]
  proc = subprocess.run(cmd, cwd=REPO, env=child_env, capture_output=True, text=True, timeout=timeout)
  if check and proc.returncode != 0:
    raise AssertionError(f"{cmd} exited {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\n"
                         f"stderr:\n{proc.stderr[-6000:]}")
  return proc


def losses(workdir) -> dict[int, float]:
  """step -> loss from a workdir's metrics.jsonl (the last record of a step wins)."""
  out = {}
  for line in (pathlib.Path(workdir) / "metrics.jsonl").read_text().splitlines():
    rec = json.loads(line)
    out[rec["step"]] = rec["loss"]
  return out
