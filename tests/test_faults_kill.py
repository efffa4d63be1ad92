"""Fault injection, training: SIGKILL at random moments (during asynchronous saves too), SIGTERM.

Ten kills in a row of one tiny pretraining run, at moments drawn from three kinds: while a
checkpoint is being written asynchronously (its temporary folder exists; the run has completed
one checkpoint before, so the next start has a choice between a complete and a partial one),
after a random number of steps, and at a random time after the start (imports, compilation,
restore). After each kill the next start must resume from the newest complete checkpoint (never
a partial one), and the run that finally finishes must hold exactly the state (parameters,
optimizer, step, data order) of an uninterrupted run, with the same loss at every step.

Every run uses the same config and total_steps, so the step compiles once (persistent cache).
"""

import json
import os
import random
import signal
import statistics
import subprocess
import sys
import time

import numpy as np
import pytest

from experiments.training.metrics_writer import read_metrics
from tests import pretrain_runner as pr

pytestmark = [pytest.mark.faults, pytest.mark.slow]  # ~12 process starts: minutes on 2 cores

STEPS, EVERY, KEEP = 48, 2, 2
# More kills or another draw of the moments: HTT_FAULTS_KILLS=30 HTT_FAULTS_SEED=7 (STEPS grows).
KILLS = int(os.environ.get("HTT_FAULTS_KILLS", 10))
SEED = int(os.environ.get("HTT_FAULTS_SEED", 0))
STEPS = max(STEPS, 4 * KILLS + 8)  # each kill lets the run advance a few steps


def _args(workdir, data, every=EVERY):
  return pr.tiny_args(workdir, data, f"--config.total_steps={STEPS}",
                      f"--config.checkpoint_every={every}", f"--config.keep_checkpoints={KEEP}",
                      "--config.log_every=1", "--config.export_backbone=False")


def _start(args, log) -> subprocess.Popen:
  path = os.pathsep.join(p for p in (str(pr.REPO), os.environ.get("PYTHONPATH", "")) if p)
  env = dict(os.environ, PYTHONPATH=path, JAX_PLATFORMS="cpu",
             XLA_FLAGS="--xla_force_host_platform_device_count=1")
  return subprocess.Popen([sys.executable, "-m", "experiments.pretrain", *args], cwd=pr.REPO,
                          env=env, stdout=log, stderr=subprocess.STDOUT)


def _tmp_step(name: str) -> int:
  head = name.split(".")[0]
  return int(head) if head.isdigit() else -1


def _listing(workdir) -> tuple[list[int], list[str]]:
  """(complete checkpoint steps, names of temporary folders of unfinished saves)."""
  try:
    names = os.listdir(workdir / "checkpoints")
  except FileNotFoundError:
    return [], []
  return sorted(int(n) for n in names if n.isdigit()), sorted(n for n in names if "tmp" in n)


def _lines(path) -> int:
  try:
    with open(path, "rb") as f:
      return f.read().count(b"\n")
  except FileNotFoundError:
    return 0


def _wait(proc, ready, what, timeout=600.0, poll=0.002) -> None:
  t0 = time.monotonic()
  while not ready():
    if proc.poll() is not None:
      raise AssertionError(f"the run exited ({proc.returncode}) before {what}")
    if time.monotonic() - t0 > timeout:
      proc.kill()
      raise AssertionError(f"no {what} within {timeout} s")
    time.sleep(poll)


def _state(workdir, step):
  """(state leaves by path as numpy, Grain iterator state) of checkpoint `step`."""
  from experiments.training import checkpointing
  leaves = checkpointing.read_leaves(workdir, step)
  data = json.loads((workdir / "checkpoints" / str(step) / "data" / "process_0-of-1.json").read_text())
  return leaves, data


def _resumed_step(log_text: str) -> int | None | str:
  """The step a run said it resumed from; None if it started from scratch; "" if it never said."""
  for line in log_text.splitlines():
    if line.startswith("resumed from this workdir's checkpoint at step "):
      return int(line.split("at step ")[1].split(";")[0])
    if line.startswith("initialised from scratch"):
      return None
  return ""


@pytest.fixture(scope="module")
def reference(tiny_dataset, tmp_path_factory):
  """(workdir, seconds to its first step) of the uninterrupted run.

  It saves only its final step: what is compared (final state, every step's loss) does not
  depend on checkpoint_every, and 23 asynchronous saves fewer are a good part of its CPU time."""
  ref = tmp_path_factory.mktemp("reference") / "run"
  with open(ref.parent / "reference.log", "w") as log:
    proc = _start(_args(ref, tiny_dataset, every=STEPS), log)
    t0 = time.monotonic()
    _wait(proc, lambda: _lines(ref / "metrics.jsonl") > 0, "the first step")
    startup_s = time.monotonic() - t0
    assert proc.wait(timeout=900) == 0, (ref.parent / "reference.log").read_text()[-3000:]
  return ref, startup_s


def _same_as_reference(work, ref) -> None:
  got, want = _state(work, STEPS), _state(ref, STEPS)
  assert got[1] == want[1]  # Grain iterator state: the same data order
  assert sorted(got[0]) == sorted(want[0])
  different = [k for k in want[0] if not np.array_equal(got[0][k], want[0][k])]
  assert not different, different[:5]  # params, optimizer state and step, bitwise
  assert pr.losses(work) == pr.losses(ref)  # every step's loss, bitwise
  # One record per step: steps a killed run logged after its last checkpoint are not repeated.
  steps = [r["step"] for r in read_metrics(work)]
  assert steps == list(range(1, STEPS + 1)), steps


def test_ten_sigkills_at_random_moments_lose_nothing(reference, tiny_dataset, tmp_path):
  rng = random.Random(SEED)
  ref, startup_s = reference
  work = tmp_path / "killed"
  startups = [startup_s]  # seconds to the first step (the reference's includes compiling)
  modes = (["save", "steps", "save", "start", "steps"] * KILLS)[:KILLS]  # save:steps:start 2:2:1
  rng.shuffle(modes)
  records = []
  for i, mode in enumerate(modes):
    complete_before, _ = _listing(work)
    logged_before = _lines(work / "metrics.jsonl")
    log_path = tmp_path / f"kill{i}.log"
    with open(log_path, "w") as log:
      proc = _start(_args(work, tiny_dataset), log)
      t0 = time.monotonic()
      if mode == "start":  # anywhere in the start (imports, compilation, restore), first step
        target = rng.uniform(0.2, 1.0) * statistics.median(startups)
        _wait(proc, lambda: time.monotonic() - t0 > target or
              _lines(work / "metrics.jsonl") > logged_before, "the kill time", poll=0.01)
      else:
        _wait(proc, lambda: _lines(work / "metrics.jsonl") > logged_before, "a first step")
        startups.append(time.monotonic() - t0)
      if mode == "save":  # once this run has completed a checkpoint, during its next save
        newest = max(complete_before, default=0)
        _wait(proc, lambda: max(_listing(work)[0], default=0) > newest, "a complete checkpoint")
        newest = max(_listing(work)[0])
        _wait(proc, lambda: any(_tmp_step(n) > newest for n in _listing(work)[1]),
              "the next checkpoint save")
        time.sleep(rng.uniform(0.0, 0.02))
      elif mode == "steps":  # a random point a few steps in
        k = rng.randint(0, 3)
        _wait(proc, lambda: _lines(work / "metrics.jsonl") > logged_before + k, f"step +{k + 1}")
        time.sleep(rng.uniform(0.0, 0.3))
      tmp_at_kill = _listing(work)[1]
      assert proc.poll() is None, f"run {i} finished before its kill; raise STEPS"
      proc.send_signal(signal.SIGKILL)
      assert proc.wait(timeout=60) == -signal.SIGKILL
    complete, tmp = _listing(work)
    records.append({"mode": mode, "after_s": round(time.monotonic() - t0, 2),
                    "complete": complete, "unfinished_saves": tmp,
                    "during_save": bool(tmp_at_kill and tmp)})
    # Nothing complete is ever lost: the newest checkpoint only moves forward, keep-N holds.
    assert max(complete, default=0) >= max(complete_before, default=0), records
    # Old ones are deleted after a new one is complete: a kill in between leaves one extra.
    assert len(complete) <= KEEP + 2, records
    # This start resumed from what the previous kill left complete (if it got that far).
    said = _resumed_step(log_path.read_text())
    expect = max(complete_before) if complete_before else None
    assert said in ("", expect), (i, said, expect, records)

  with open(tmp_path / "final.log", "w") as log:
    proc = _start(_args(work, tiny_dataset), log)
    assert proc.wait(timeout=900) == 0, (tmp_path / "final.log").read_text()[-3000:]
  last_complete = max(records[-1]["complete"]) if records[-1]["complete"] else None
  assert _resumed_step((tmp_path / "final.log").read_text()) == last_complete
  complete, tmp = _listing(work)
  assert complete[-1] == STEPS and len(complete) == KEEP, complete  # keep-N honoured in the end
  assert tmp == [], tmp  # leftovers of killed saves are cleaned up

  saves_hit = sum(r["during_save"] for r in records)
  print(json.dumps({"kills": len(records), "during_save": saves_hit,
                    "startups_s": [round(x, 1) for x in startups],
                    "records": records}))
  assert saves_hit >= 1, records  # the test must have hit the asynchronous save at least once

  _same_as_reference(work, ref)


def test_sigterm_saves_the_step_it_stops_at_and_resuming_loses_nothing(reference, tiny_dataset,
                                                                       tmp_path):
  """SIGTERM (a scheduler's preemption, or Ctrl-C) at random moments, three times: each run
  exits 0 with a checkpoint at the last step it logged (no scheduled save in between: only the
  stop saves), and the finished run equals the uninterrupted one."""
  rng = random.Random(f"{SEED}-sigterm")
  ref, _ = reference
  work = tmp_path / "stopped"
  args = _args(work, tiny_dataset, every=10 * STEPS)
  for i in range(3):
    logged_before = _lines(work / "metrics.jsonl")
    log_path = tmp_path / f"sigterm{i}.log"
    with open(log_path, "w") as log:
      proc = _start(args, log)
      k = rng.randint(1, 4)
      _wait(proc, lambda: _lines(work / "metrics.jsonl") >= logged_before + k, f"{k} steps")
      time.sleep(rng.uniform(0.0, 0.3))
      assert proc.poll() is None, f"run {i} finished before its SIGTERM"
      proc.send_signal(signal.SIGTERM)
      assert proc.wait(timeout=600) == 0, log_path.read_text()[-3000:]
    complete, tmp = _listing(work)
    last_logged = max(pr.losses(work))
    assert complete and complete[-1] == last_logged and tmp == [], (i, complete, last_logged)
  with open(tmp_path / "final.log", "w") as log:
    proc = _start(args, log)
    assert proc.wait(timeout=900) == 0, (tmp_path / "final.log").read_text()[-3000:]
  _same_as_reference(work, ref)
