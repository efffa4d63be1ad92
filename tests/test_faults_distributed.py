"""Fault injection, multi-process: a lost process ends the other promptly; SIGTERM stops both.

Two processes pretrain over loopback (jax.distributed, gloo collectives).

Kill: one of them SIGKILLs itself right after step 1, with no checkpoint save in flight (the next
collective is step 2's all-reduce). The survivor must exit on its own, non-zero, with this program's
message saying what to do, within a bound far below jax's own timeouts (the run's
`--heartbeat_timeout_s` and the 300 s shutdown barrier): without the survivor's immediate exit in
experiments/pretrain.py it waits in jax.distributed's shutdown barrier until a timeout. (A peer
lost while the survivor waits in a checkpoint's cross-process barrier, e.g. orbax's save
finalize, is noticed only by jax's heartbeat: a known gap, not tested here; resuming from the
checkpoints of killed runs is tested in test_faults_kill.py and test_pretrain.py.)

SIGTERM: only one process is signalled. Both must stop and save at the same step (a save is a
collective: stopping at different steps deadlocks), exit 0, and a restart must resume from that
checkpoint and finish.

Same config and total_steps as tests/test_pretrain.py's two-process test: one compilation.
"""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from experiments.training.metrics_writer import read_metrics
from tests import pretrain_runner as pr

pytestmark = [pytest.mark.faults, pytest.mark.slow]  # two processes on 2 cores: minutes

HEARTBEAT_S = 120  # jax's own detection of the lost peer: far beyond the bound below
BOUND_S = 40  # a loaded 2-core machine; the survivor normally exits within a second or two
STEPS = 6

# experiments.pretrain sending itself a signal right after it logs a step (every process logs,
# only process 0 writes): HTT_TEST_SIGNAL_AT="process:step:SIGNAME,...", once the file
# HTT_TEST_SIGNAL_AFTER (if set) exists.
_SIGNAL_CHILD = r"""
import os, signal, sys, time
from experiments.training import metrics_writer
after = os.environ.get("HTT_TEST_SIGNAL_AFTER")
me = int(sys.argv[sys.argv.index("--process_id") + 1])
at = {int(s): getattr(signal, name) for p, s, name in
      (x.split(":") for x in os.environ["HTT_TEST_SIGNAL_AT"].split(",")) if int(p) == me}
_write = metrics_writer.MetricsWriter.write
def write(self, step, metrics):
  _write(self, step, metrics)
  if step in at:
    while after and not os.path.exists(after):
      time.sleep(0.01)
    os.kill(os.getpid(), at[step])
metrics_writer.MetricsWriter.write = write
from absl import app
from experiments import pretrain
sys.argv = ["pretrain"] + sys.argv[1:]
app.run(pretrain.main)
"""


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _start_two(args, logdir, tag, *, signal_at: str | None = None, signal_after=None):
  """Starts experiments.pretrain as processes 0 and 1 over loopback; returns (procs, log files)."""
  port = _free_port()
  path = os.pathsep.join(p for p in (str(pr.REPO), os.environ.get("PYTHONPATH", "")) if p)
  env = dict(os.environ, PYTHONPATH=path, JAX_PLATFORMS="cpu",
             XLA_FLAGS="--xla_force_host_platform_device_count=1")
  cmd = [sys.executable, "-m", "experiments.pretrain"]
  if signal_at is not None:
    env["HTT_TEST_SIGNAL_AT"] = signal_at
    env["HTT_TEST_SIGNAL_AFTER"] = str(signal_after or "")
    cmd = [sys.executable, "-c", _SIGNAL_CHILD]
  logs = [open(logdir / f"{tag}{i}.log", "w+") for i in range(2)]  # files: pipes can fill and block
  procs = [subprocess.Popen(cmd + [*args, "--coordinator", f"127.0.0.1:{port}", "--num_processes", "2",
                                   "--process_id", str(i), "--heartbeat_timeout_s", str(HEARTBEAT_S)],
                            cwd=pr.REPO, env=env, stdout=logs[i], stderr=subprocess.STDOUT)
           for i in range(2)]
  return procs, logs


def _finish(procs, logs, timeout) -> list[str]:
  """Waits up to `timeout` s for both (then kills them); returns their outputs."""
  deadline = time.monotonic() + timeout
  try:
    for p in procs:
      try:
        p.wait(timeout=max(deadline - time.monotonic(), 0.1))
      except subprocess.TimeoutExpired:
        pass
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
      p.wait()
  outs = []
  for log in logs:
    log.seek(0)
    outs.append(log.read())
    log.close()
  return outs


def _args(workdir, data, *extra):
  return pr.tiny_args(workdir, data, f"--config.total_steps={STEPS}", "--config.log_every=1", *extra)


@pytest.mark.parametrize("victim", [1, 0], ids=["kill_process_1", "kill_coordinator"])
def test_a_killed_process_ends_the_other_with_a_clear_error(tiny_dataset, tmp_path, victim):
  procs, logs = _start_two(_args(tmp_path, tiny_dataset, f"--config.checkpoint_every={STEPS}"),
                           tmp_path, "process", signal_at=f"{victim}:1:SIGKILL")
  survivor = procs[1 - victim]
  took = None
  try:
    try:
      procs[victim].wait(timeout=900)
    except subprocess.TimeoutExpired:
      raise AssertionError(f"process {victim} did not reach step 1 within 900 s") from None
    killed_at = time.monotonic()
    assert procs[victim].returncode == -signal.SIGKILL, procs[victim].returncode
    try:
      survivor.wait(timeout=BOUND_S)
      took = time.monotonic() - killed_at
    except subprocess.TimeoutExpired:
      pass
  finally:
    out = _finish(procs, logs, timeout=0)[1 - victim]
  assert took is not None, (f"process {1 - victim} still running {BOUND_S} s after process {victim} "
                            f"was killed: it hangs\n{out[-3000:]}")
  print(f"survivor {1 - victim} exited {survivor.returncode} {took:.1f} s after the kill")
  assert survivor.returncode != 0, out[-3000:]
  # This program's message (not jax's abort after its timeouts): what happened and what to do.
  assert f"process {1 - victim} of 2: training stopped" in out, out[-3000:]
  assert "restart all 2 processes" in out, out[-3000:]


def _run_two(args, logdir, tag, **kw) -> list[str]:
  """Runs both processes to their end; asserts both exit 0; returns their outputs."""
  procs, logs = _start_two(args, logdir, tag, **kw)
  outs = _finish(procs, logs, timeout=600)
  for i, (p, out) in enumerate(zip(procs, outs)):
    assert p.returncode == 0, f"process {i} exited {p.returncode}\n{out[-3000:]}"
  return outs


def test_sigterm_to_one_process_stops_both_at_one_step_and_resuming_completes(tiny_dataset, tmp_path):
  """Process 1 alone gets SIGTERM after step 2 (no scheduled save before the last step): both
  save step 3, the next step where the flags are exchanged, and exit 0; a restart finishes."""
  args = _args(tmp_path, tiny_dataset, f"--config.checkpoint_every={STEPS}",
               "--config.export_backbone=False")
  outs = _run_two(args, tmp_path, "stopped", signal_at="1:2:SIGTERM")
  assert "process 1: SIGTERM" in outs[1], outs[1][-3000:]
  assert '"end_step": 3' in outs[0], outs[0][-3000:]  # process 0 logs the summary
  ckpt = tmp_path / "checkpoints"
  assert sorted(int(n) for n in os.listdir(ckpt) if n.isdigit()) == [3]
  assert (ckpt / "3" / "_CHECKPOINT_METADATA").is_file()
  data_states = sorted(n for n in os.listdir(ckpt / "3" / "data") if n.startswith("process_"))
  assert data_states == ["process_0-of-2.json", "process_1-of-2.json"]  # both saved step 3

  outs = _run_two(args, tmp_path, "resumed")
  assert "resumed from this workdir's checkpoint at step 3" in outs[0], outs[0][-3000:]
  assert f'"end_step": {STEPS}' in outs[0], outs[0][-3000:]
  assert [r["step"] for r in read_metrics(tmp_path)] == list(range(1, STEPS + 1))
