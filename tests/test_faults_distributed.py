"""Fault injection, multi-process: a SIGKILLed process ends the other one promptly and clearly.

Two processes pretrain over loopback (jax.distributed, gloo collectives). Once the checkpoint
of step 2 is complete, one of them is SIGKILLed. The survivor must exit on its own, with a
non-zero status and a message that says a process was lost, within a bounded time (the
`--heartbeat_timeout_s` of the run plus a margin for a loaded machine) instead of hanging in
a collective; the complete checkpoint stays on disk for the restart.

Same config and total_steps as tests/test_pretrain.py's two-process test: one compilation.
"""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from tests import pretrain_runner as pr

pytestmark = [pytest.mark.faults, pytest.mark.slow]  # two processes compile on 2 cores: minutes

HEARTBEAT_S = 10
MARGIN_S = 60  # a loaded 2-core machine; the survivor normally exits within a second or two


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


@pytest.mark.parametrize("victim", [1, 0], ids=["kill_process_1", "kill_coordinator"])
def test_a_killed_process_ends_the_other_with_a_clear_error(tiny_dataset, tmp_path, victim):
  args = pr.tiny_args(tmp_path, tiny_dataset, "--config.total_steps=6", "--config.checkpoint_every=2",
                      "--config.log_every=1")
  port = _free_port()
  path = os.pathsep.join(p for p in (str(pr.REPO), os.environ.get("PYTHONPATH", "")) if p)
  env = dict(os.environ, PYTHONPATH=path, JAX_PLATFORMS="cpu",
             XLA_FLAGS="--xla_force_host_platform_device_count=1")
  logs = [open(tmp_path / f"process{i}.log", "w+") for i in range(2)]
  procs = [subprocess.Popen([sys.executable, "-m", "experiments.pretrain", *args, "--coordinator",
                             f"127.0.0.1:{port}", "--num_processes", "2", "--process_id", str(i),
                             "--heartbeat_timeout_s", str(HEARTBEAT_S)],
                            cwd=pr.REPO, env=env, stdout=logs[i], stderr=subprocess.STDOUT)
           for i in range(2)]
  survivor = procs[1 - victim]
  try:
    t0 = time.monotonic()
    while not (tmp_path / "checkpoints" / "2").is_dir():
      assert all(p.poll() is None for p in procs), "a process exited before the first checkpoint"
      assert time.monotonic() - t0 < 900, "no checkpoint within 900 s"
      time.sleep(0.05)
    assert survivor.poll() is None, "the run finished before the kill"
    procs[victim].send_signal(signal.SIGKILL)
    killed_at = time.monotonic()
    try:
      survivor.wait(timeout=HEARTBEAT_S + MARGIN_S)
    except subprocess.TimeoutExpired:
      raise AssertionError(f"process {1 - victim} still running {HEARTBEAT_S + MARGIN_S} s after "
                           f"process {victim} was killed: it hangs") from None
    took = time.monotonic() - killed_at
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
      p.wait()
  logs[1 - victim].seek(0)
  out = logs[1 - victim].read()
  for log in logs:
    log.close()
  print(f"survivor {1 - victim} exited {survivor.returncode} {took:.1f} s after the kill "
        f"({'its own message' if 'training stopped' in out else 'JAX abort'})")
  assert survivor.returncode != 0, out[-3000:]
  # Either this program's message (the failed collective reached Python first) or JAX's own
  # (its coordination service noticed the missing heartbeats first and ends the process).
  ours = f"process {1 - victim} of 2: training stopped" in out and "restart all 2 processes" in out
  theirs = "Terminating process because the JAX distributed service detected fatal errors" in out
  assert ours or theirs, out[-3000:]
  # Work is not lost: step 2's checkpoint is complete, ready for the restart.
  assert (tmp_path / "checkpoints" / "2" / "_CHECKPOINT_METADATA").is_file()
