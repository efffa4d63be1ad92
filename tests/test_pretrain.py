"""End-to-end pretraining: exact resume after SIGKILL, sharding, export, start-up errors."""

import json
import re
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

from tests import pretrain_runner as pr

K = 3  # checkpoint step; runs are 2K steps
# One setting for every run of the reference program: identical programs hit the compile cache.
# Batch 8 = 4 samples per pair, so the same run also fits a 4-device mesh.
RUN = (f"--config.total_steps={2 * K}", "--config.log_every=1", f"--config.checkpoint_every={K}",
       "--config.batch_size=8")


@pytest.fixture(scope="module")
def reference_run(tiny_dataset, tmp_path_factory):
  workdir = tmp_path_factory.mktemp("ref")
  proc = pr.run(pr.tiny_args(workdir, tiny_dataset, *RUN, f"--config.figure_every={K}"))
  workdir.with_suffix(".stderr").write_text(proc.stderr)  # beside the workdir, not in it
  return workdir


def _reconstruction_figures(workdir) -> list[str]:
  """Names of the reconstruction figures, each checked to be a readable image."""
  import cv2
  paths = sorted((workdir / "figures").glob("reconstructions_*.png"))
  for p in paths:
    assert cv2.imread(str(p)) is not None, p
  return [p.name for p in paths]


def test_uninterrupted_run_writes_everything(reference_run):
  losses = pr.losses(reference_run)
  assert sorted(losses) == list(range(1, 2 * K + 1))
  assert all(np.isfinite(v) for v in losses.values())
  assert sorted(p.name for p in (reference_run / "checkpoints").iterdir() if p.name.isdigit()) == [str(K), str(2 * K)]
  assert (reference_run / "backbone" / "backbone.json").is_file()
  assert (reference_run / "figures" / "loss_curves.png").is_file()
  assert _reconstruction_figures(reference_run) == [f"reconstructions_{s:07d}.png" for s in (K, 2 * K)]
  assert list((reference_run / "tensorboard").iterdir())


def test_console_shows_no_library_info_records_and_the_log_file_keeps_them(reference_run):
  info = re.compile(r"^I\d{4} \d\d:\d\d:\d\d")  # absl's INFO record prefix
  assert not [l for l in reference_run.with_suffix(".stderr").read_text().splitlines() if info.match(l)]
  log = (reference_run / "logs" / "pretrain.INFO").read_text()
  assert "checkpoint_manager.py" in log and len([l for l in log.splitlines() if info.match(l)]) > 10


def test_sigkill_after_checkpoint_then_resume_is_bitwise_exact(reference_run, tiny_dataset, tmp_path):
  args = pr.tiny_args(tmp_path, tiny_dataset, *RUN)
  killed = pr.run(args, kill_after_checkpoint=K, check=False)
  assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
  assert max(pr.losses(tmp_path)) >= K
  resumed = pr.run(args)
  assert f"resumed from this workdir's checkpoint at step {K}" in resumed.stdout
  ref, got = pr.losses(reference_run), pr.losses(tmp_path)
  for step in range(K + 1, 2 * K + 1):
    assert got[step] == ref[step], (step, got[step], ref[step])  # bitwise on CPU


@pytest.mark.slow  # ~2.3 min; test_checkpointing restores onto another mesh in the default run
def test_fsdp_mesh_on_4_devices_matches_one_device(reference_run, tiny_dataset, tmp_path):
  out = pr.run(pr.tiny_args(tmp_path, tiny_dataset, *RUN, "--config.export_backbone=False",
                            "--config.mesh=(('data', 2), ('fsdp', 2))", f"--config.figure_every={2 * K}"),
               devices=4)
  assert "mesh {'data': 2, 'fsdp': 2}; 4 device(s)" in out.stdout
  assert _reconstruction_figures(tmp_path) == [f"reconstructions_{2 * K:07d}.png"]  # sharded params
  one, four = pr.losses(reference_run), pr.losses(tmp_path)
  assert sorted(one) == sorted(four) == list(range(1, 2 * K + 1))
  np.testing.assert_allclose([four[s] for s in one], [one[s] for s in one], rtol=2e-5)


def test_backbone_loads_without_training_code_and_reproduces_embeddings(reference_run, tiny_dataset):
  import os

  import jax
  import ml_collections

  from data_pipelines import pipeline
  from experiments.training import checkpointing
  from experiments.training.trainer import build
  from htt_jax import backbone as backbone_lib
  from htt_jax.model import htt as model_lib

  cfg = ml_collections.ConfigDict(json.loads((reference_run / "config.json").read_text()))
  cfg.pairs = tuple(tuple(p) for p in cfg.pairs)
  cfg.mesh = tuple(tuple(a) for a in cfg.mesh)
  model, _, _, abstract, _, _ = build(cfg)
  params, _ = checkpointing.restore_params(reference_run, abstract.params, where="test")
  exported = backbone_lib.load_backbone(reference_run / "backbone").params
  for a, b in zip(jax.tree.leaves(exported), jax.tree.leaves({k: params[k] for k in exported})):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # the training-time parameters

  batch = next(iter(pipeline.task_dataset(tiny_dataset, split="classification", fold=None, sensor="gsmini",
                                          batch_size=2, image_size=cfg.model.image_size, seed=0,
                                          shuffle=False, repeat=False)))
  np.save(reference_run / "x.npy", batch["x"])
  # Fresh compiles on both sides: a persistent-cache entry written by a process with other XLA
  # settings may round differently in the last bit.
  jax.config.update("jax_enable_compilation_cache", False)
  try:
    expected = np.asarray(jax.jit(lambda p, x: model_lib.embed(model, p, "gsmini", x))(params, batch["x"]))
  finally:
    jax.config.update("jax_enable_compilation_cache", True)
  child = f"""
import sys, numpy as np, jax
jax.config.update("jax_enable_compilation_cache", False)
import htt_jax
bb = htt_jax.load_backbone({str(reference_run / 'backbone')!r})
from htt_jax.model.htt import embed
x = np.load({str(reference_run / 'x.npy')!r})
out = np.asarray(jax.jit(lambda p, x: embed(bb.model, p, "gsmini", x))(bb.params, x))
np.save({str(reference_run / 'emb.npy')!r}, out)
banned = [m for m in sys.modules if m in ("optax", "grain", "htt_jax.pretraining.train_step",
          "experiments.training.trainer", "htt_jax.pretraining.optimizer", "data_pipelines.pipeline",
          "experiments.training.checkpointing")]
print("BANNED", banned)
"""
  proc = subprocess.run([sys.executable, "-c", child], cwd=pr.REPO, capture_output=True, text=True,
                        env=dict(os.environ, PYTHONPATH=str(pr.REPO)), timeout=300)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "BANNED []" in proc.stdout, proc.stdout
  np.testing.assert_array_equal(np.load(reference_run / "emb.npy"), expected)


def test_unknown_config_key_fails_naming_it(tiny_dataset, tmp_path):
  proc = pr.run(pr.tiny_args(tmp_path, tiny_dataset, "--config.not_a_key=3"), check=False)
  assert proc.returncode != 0 and "not_a_key" in proc.stderr


def _one_line_error(proc) -> str:
  """The program's last stderr line, after checking it ended with it and no traceback."""
  assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
  last = proc.stderr.strip().splitlines()[-1]
  assert last.startswith("pretrain: error: "), proc.stderr[-3000:]
  return last


def test_data_root_that_is_not_a_store_fails_naming_it(tmp_path):
  bogus = tmp_path / "not_a_store"
  bogus.mkdir()
  proc = pr.run(pr.tiny_args(tmp_path / "w", bogus), check=False)
  assert f"config.data.root='{bogus}' is not an HPT store" in _one_line_error(proc)


def test_missing_config_file_fails_in_one_line(tmp_path):
  proc = pr.run(["--config", str(tmp_path / "nope.py"), "--workdir", str(tmp_path / "w")], check=False)
  assert str(tmp_path / "nope.py") in _one_line_error(proc)


def test_workdir_of_another_config_fails_in_one_line(reference_run, tiny_dataset, tmp_path):
  shutil.copytree(reference_run / "checkpoints", tmp_path / "w" / "checkpoints")
  proc = pr.run(pr.tiny_args(tmp_path / "w", tiny_dataset, "--config.model.dim=24"), check=False)
  line = _one_line_error(proc)
  assert "workdir" in line and "another model shape" in line and "another workdir" in line


def test_checkpoint_of_another_model_shape_fails_naming_it(reference_run, tiny_dataset, tmp_path):
  proc = pr.run(pr.tiny_args(tmp_path, tiny_dataset, f"--config.resume_from={reference_run}",
                             "--config.model.dim=24"), check=False)
  _one_line_error(proc)
  assert "config.resume_from" in proc.stderr and "another model shape" in proc.stderr
  assert "checkpoint [3, 16] vs model [3, 8]" in proc.stderr  # names the parameters and both shapes


def _free_port() -> int:
  import socket
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _two_processes(args, logdir, *, kill_after_checkpoint=None, timeout=300):
  """Runs experiments.pretrain as 2 processes over loopback; returns their outputs."""
  import os
  port = _free_port()
  env = dict(os.environ, PYTHONPATH=str(pr.REPO), JAX_PLATFORMS="cpu",
             XLA_FLAGS="--xla_force_host_platform_device_count=1")
  cmd = [sys.executable, "-m", "experiments.pretrain"]
  if kill_after_checkpoint is not None:
    env["HTT_TEST_KILL_AFTER_CHECKPOINT"] = str(kill_after_checkpoint)
    cmd = [sys.executable, "-c", pr._CHILD]
  logs = [open(logdir / f"process{i}.log", "w+") for i in range(2)]  # files: pipes can fill and block
  procs = [subprocess.Popen(cmd + [*args, "--coordinator", f"127.0.0.1:{port}", "--num_processes", "2",
                                   "--process_id", str(i)], cwd=pr.REPO, env=env, text=True,
                            stdout=logs[i], stderr=subprocess.STDOUT) for i in range(2)]
  outs = []
  for p, log in zip(procs, logs):
    p.wait(timeout=timeout)
    log.seek(0)
    outs.append(log.read())
    log.close()
    expected = 0 if kill_after_checkpoint is None else -signal.SIGKILL
    assert p.returncode == expected, outs[-1][-4000:]
  return outs


@pytest.mark.slow  # ~4 min here: two processes compile the sharded step on 2 cores (CI runs -m slow)
def test_two_processes_on_loopback_train_checkpoint_and_resume(tiny_dataset, tmp_path):
  args = pr.tiny_args(tmp_path, tiny_dataset, "--config.total_steps=6", "--config.checkpoint_every=2",
                      "--config.log_every=1")
  out = _two_processes(args, tmp_path, kill_after_checkpoint=4)  # both die right after step 4's save
  assert "2 device(s), 2 process(es)" in out[0]
  assert {p.name for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit()} == {"2", "4"}
  out = _two_processes(args, tmp_path)
  assert "resumed from this workdir's checkpoint at step 4" in out[0]
  assert (tmp_path / "backbone" / "backbone.json").is_file()
  losses = pr.losses(tmp_path)
  assert sorted(losses) == list(range(1, 7)) and all(np.isfinite(v) for v in losses.values())
