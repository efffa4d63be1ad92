"""Fault injection, dataset writes: a simulator or ingestion run SIGKILLed midway.

Each writer runs as its command-line program in a subprocess and is killed (SIGKILL: no clean-up
code runs) at a random episode, at a random moment after its first shard is complete, and at
the worst moment: with the manifest written, just before the finished dataset is renamed into
place. After every kill the target directory must not be accepted as a dataset by the loader,
the validator or the Grain pipeline; running the same command again must then complete it, equal
to a dataset written without interruption, and remove the temp folders the killed runs left.
"""

import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from data_pipelines import pipeline
from data_pipelines.ingest import export as ingest_export
from data_pipelines.ingest import recording as ingest
from data_pipelines.store import hpt_store, temp_siblings, validate
from data_pipelines.store.zarr_arrays import StoreError
from tests import pretrain_runner as pr
from tests import store_fixtures as F

pytestmark = pytest.mark.faults

SEED = 0

# Runs a module's main like `python -m`, SIGKILLing itself at HTT_FAULT_POINT:
#   "episode:N"    when the N-th episode is about to be written into a shard;
#   "rename:PATH"  when the finished dataset is about to be renamed to PATH.
_CHILD = r"""
import os, runpy, signal, sys
point = os.environ["HTT_FAULT_POINT"]
if point.startswith("rename:"):
  final = point.split(":", 1)[1]
  real_rename = os.rename
  def rename(src, dst, *a, **kw):
    if os.fspath(dst) == final:
      os.kill(os.getpid(), signal.SIGKILL)
    return real_rename(src, dst, *a, **kw)
  os.rename = rename
elif point.startswith("episode:"):
  n = int(point.split(":")[1])
  from data_pipelines.store import hpt_store
  real_add = hpt_store._ShardWriter.add
  count = [0]
  def add(self, ep):
    count[0] += 1
    if count[0] == n:
      os.kill(os.getpid(), signal.SIGKILL)
    return real_add(self, ep)
  hpt_store._ShardWriter.add = add
module = sys.argv[1]
sys.argv = [module] + sys.argv[2:]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


def _env():
  return dict(os.environ, PYTHONPATH=str(pr.REPO), JAX_PLATFORMS="cpu")


def _run(module, args, *, point=None, timeout=900) -> subprocess.CompletedProcess:
  env = _env()
  if point is None:
    cmd = [sys.executable, "-m", module, *args]
  else:
    env["HTT_FAULT_POINT"] = point
    cmd = [sys.executable, "-c", _CHILD, module, *args]
  return subprocess.run(cmd, cwd=pr.REPO, env=env, capture_output=True, text=True, timeout=timeout)


def _kill_when(module, args, ready, delay_s: float) -> int:
  """Starts the writer, SIGKILLs it `delay_s` after `ready()` holds; returns its exit status."""
  proc = subprocess.Popen([sys.executable, "-m", module, *args], cwd=pr.REPO, env=_env(),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  try:
    t0 = time.monotonic()
    while not ready() and proc.poll() is None:
      assert time.monotonic() - t0 < 600, f"{module}: not ready within 600 s"
      time.sleep(0.005)
    time.sleep(delay_s)
  finally:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
  return proc.returncode


def _not_a_dataset(out) -> None:
  """The loader, the validator and the Grain pipeline all refuse `out`."""
  with pytest.raises(StoreError):
    hpt_store.open_dataset(out)
  assert any(p.error for p in validate.validate(out))
  with pytest.raises(Exception):
    pipeline.pretrain_dataset(out, pairs=[("xela", "dtact9")], batch_size=2, image_size=8, seed=0)


def _same_dataset(a, b) -> None:
  """Same manifest (but its timestamps) and the same numbers in every window of every sensor."""
  ma, mb = hpt_store.read_manifest(a), hpt_store.read_manifest(b)
  for m in (ma, mb):  # when and how fast it was written may differ, nothing else
    m.pop("created")
    for k in ("seconds", "workers"):
      m["provenance"].pop(k, None)
    for r in m["provenance"].get("recordings", []):
      r.pop("ingested")
  assert ma == mb
  da, db = hpt_store.open_dataset(a), hpt_store.open_dataset(b)
  assert da.num_windows == db.num_windows
  np.testing.assert_array_equal(da._w_first_frame, db._w_first_frame)
  for j, s in enumerate(da.sensor_names):
    ids = np.flatnonzero(da._w_first_frame[:, j] >= 0)
    np.testing.assert_array_equal(da.read_frames(s, ids), db.read_frames(s, ids))
    np.testing.assert_array_equal(da.read_references(s, ids), db.read_references(s, ids))


def _kill_three_ways_then_complete(module, args, out, episodes, reference, rng, timed) -> list[str]:
  """Kills at a random episode, at a random moment (`timed`), before the final rename."""
  kills = []
  n = rng.randint(2, episodes)
  proc = _run(module, args, point=f"episode:{n}")
  assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
  _not_a_dataset(out)
  kills.append(f"at episode {n}")

  what, ready, delay = timed(rng)
  code = _kill_when(module, args, ready, delay)
  assert code == -signal.SIGKILL, f"{module} exited {code} before the kill {what}"
  _not_a_dataset(out)
  kills.append(what)

  proc = _run(module, args, point=f"rename:{out}")
  assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
  _not_a_dataset(out)
  # The dataset was complete, in the temporary folder only: given that folder, the loader would
  # take it, so only the rename into place keeps a half-written target from looking whole.
  (finished,) = [m.parent for m in out.parent.glob(f".{out.name}.*/manifest.json")]
  assert hpt_store.open_dataset(finished).num_windows > 0
  kills.append("just before the final rename")

  proc = _run(module, args)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert [p for p in validate.validate(out) if p.error] == []
  _same_dataset(out, reference)
  # The three killed runs' temp folders (one holding a whole dataset) are gone.
  assert sorted(p.name for p in out.parent.glob(f".{out.name}.*")) == []
  return kills


def test_temp_folders_of_dead_writers_are_removed_and_live_ones_kept(tmp_path):
  """A rerun removes what killed writers left, never the temp folder of a running writer (a
  concurrent run for the same output), another host's (shared file system) or another output's."""
  live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
  dead = subprocess.Popen([sys.executable, "-c", "pass"])
  dead.wait()
  host = temp_siblings._host()
  names = {"dead": f".out.tmp-{dead.pid}-{host}-0123abcd", "live": f".out.tmp-{live.pid}-{host}-0123abcd",
           "mine": temp_siblings.new(tmp_path, ".out.tmp-").name,
           "other_host": f".out.tmp-{dead.pid}-{host}x-0123abcd",
           "other_output": f".out2.tmp-{dead.pid}-{host}-0123abcd"}
  try:
    for name in names.values():
      (tmp_path / name / "shards").mkdir(parents=True)
    removed = temp_siblings.remove_dead(tmp_path, ".out.tmp-")
    assert [p.name for p in removed] == [names["dead"]]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(v for k, v in names.items() if k != "dead")
  finally:
    live.kill()
    live.wait()


def test_killed_ingestion_leaves_no_dataset_and_rerunning_completes_it(tmp_path):
  rng = random.Random(f"{SEED}-ingest")
  episodes = [F.make_episode(i, F.PAIRS[i % 2], seconds=1.2, jitter=0.0) for i in range(6)]
  spec = ingest_export.export_recording(episodes, tmp_path / "rec", optical="images", slip="none")
  reference = tmp_path / "reference"
  ingest.ingest(spec, reference, progress=False)  # uninterrupted, in this process
  out = tmp_path / "out"
  args = ["--spec", str(spec), "--out", str(out), "--quiet"]

  def timed(rng):  # while the shard is being written: its temporary folder exists
    delay = rng.uniform(0.0, 0.1)
    return (f"{delay:.3f} s into writing", lambda: list(tmp_path.glob(".out.ingest-*/shards/.tmp-*")),
            delay)

  _kill_three_ways_then_complete("data_pipelines.ingest", args, out, len(episodes), reference, rng,
                                 timed)


@pytest.mark.slow  # four simulator runs of the tiny preset: minutes on 2 cores
def test_killed_simulator_leaves_no_dataset_and_rerunning_completes_it(tiny_dataset, tmp_path):
  rng = random.Random(f"{SEED}-simulate")
  out = tmp_path / "tiny"
  args = ["--out", str(out), "--preset", "tiny", "--seed", "0", "--workers", "1", "--no-progress"]
  episodes = hpt_store.read_manifest(tiny_dataset)["counts"]["episodes"]

  def timed(rng):  # a random moment after the first shard is complete
    delay = rng.uniform(0.0, 2.0)
    return (f"{delay:.2f} s after the first shard", lambda: list(tmp_path.glob(".tiny.tmp-*/shards/*/shard.json")),
            delay)

  _kill_three_ways_then_complete("data_pipelines.simulate", args, out, episodes, tiny_dataset, rng,
                                 timed)
