"""`python -m experiments.inspect`: the latent-space picture, cross-sensor retrieval, errors."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from experiments.evaluation import inspect
from tests import pretrain_runner as pr
from tests.conftest import REPO

WINDOWS = 70  # 180 paired test windows per pair in the tiny store: 2 blocks of 35 candidates
ORDERED = ("xela->dtact9", "dtact9->xela", "tac02->gsmini", "gsmini->tac02")


def _inspect_cli(*args) -> subprocess.CompletedProcess:
  env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
  return subprocess.run([sys.executable, "-m", "experiments.inspect", *map(str, args)], cwd=REPO, env=env,
                        capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def workdir(tiny_dataset, tmp_path_factory):
  workdir = tmp_path_factory.mktemp("inspect_run")
  pr.run(pr.tiny_args(workdir, tiny_dataset, "--config.total_steps=2", "--config.log_every=1",
                      "--config.checkpoint_every=2", "--config.batch_size=8"))
  return workdir


@pytest.fixture(scope="module")
def workdir_result(workdir, tiny_dataset, tmp_path_factory):
  out = tmp_path_factory.mktemp("inspect_out")
  proc = _inspect_cli("--backbone", workdir, "--data", tiny_dataset, "--out", out, "--windows", WINDOWS)
  assert proc.returncode == 0, proc.stderr[-4000:]
  return out, proc.stdout


def _check_numbers(result: dict, *, predictor: bool) -> None:
  for weights in ("backbone", "random"):
    assert sorted(result[weights]) == sorted(ORDERED)
    for name, r in result[weights].items():
      assert r["candidates"] == 35 and r["queries"] == 70, (weights, name, r)
      assert r["chance"] == pytest.approx(1 / r["candidates"])
      assert 0.0 <= r["pooled_top1"] <= 1.0
      if predictor:
        assert 0.0 <= r["predictor_top1"] <= 1.0
      else:
        assert r["predictor_top1"] is None


@pytest.mark.slow  # a tiny pretraining and three inspect runs through the CLI: ~2.5 min
def test_workdir_gives_picture_and_pooled_and_predictor_numbers(workdir_result, workdir):
  import cv2
  out, stdout = workdir_result
  assert cv2.imread(str(out / "embeddings.png")) is not None
  result = json.loads((out / "inspect.json").read_text())
  _check_numbers(result, predictor=True)
  assert result["inputs"]["source"] == "workdir" and result["inputs"]["backbone"] == str(workdir.resolve())
  assert result["inputs"]["windows"] == WINDOWS and result["inputs"]["seed"] == 0
  assert result["predictor_note"] is None
  assert "| xela->dtact9 | backbone |" in stdout and "| gsmini->tac02 | random |" in stdout
  assert (out / "inspect.md").read_text() in stdout


@pytest.mark.slow  # a tiny pretraining and three inspect runs through the CLI: ~2.5 min
def test_backbone_dir_skips_the_predictors_and_gives_the_same_pooled_numbers(workdir_result, workdir,
                                                                           tiny_dataset, tmp_path):
  result = inspect.run_inspect(workdir / "backbone", tiny_dataset, tmp_path, windows=WINDOWS, seed=0,
                               log=lambda *a: None)
  assert (tmp_path / "embeddings.png").is_file() and (tmp_path / "inspect.json").is_file()
  assert json.loads((tmp_path / "inspect.json").read_text())["predictor_note"] == result["predictor_note"]
  assert "predictor retrieval skipped" in result["predictor_note"]
  _check_numbers(result, predictor=False)
  from_workdir = json.loads((workdir_result[0] / "inspect.json").read_text())
  for name in ORDERED:  # same parameters, windows and blocks; the pooling differs only in rounding
    got, want = result["backbone"][name], from_workdir["backbone"][name]
    assert abs(got["pooled_top1"] - want["pooled_top1"]) <= 1 / want["queries"] + 1e-9, name


def test_pooled_retrieval_finds_a_noisy_partner_and_not_an_unrelated_one():
  rng = np.random.default_rng(0)
  query = rng.normal(size=(200, 16))
  hit = inspect.pooled_retrieval(query, query + 0.01 * rng.normal(size=query.shape), seed=1)
  assert (hit.top1, hit.candidates, hit.queries) == (1.0, 50, 200)  # 200 = 4 blocks of 50
  assert hit.chance == 1 / 50
  miss = inspect.pooled_retrieval(query, rng.normal(size=query.shape), seed=1)
  assert miss.top1 < 0.1
  ids = inspect.blocks(130, seed=0)  # 3 blocks of 43, one window left out
  assert ids.shape == (3, 43) and len(np.unique(ids)) == ids.size and ids.max() < 130


def test_predictor_error_of_a_query_and_candidate_is_the_steps_alignment_loss():
  """errors[q, c] = eq. (2)'s loss of the training step on the pair (source q, target c)."""
  from htt_jax.model.htt import HTT, ModelConfig
  from htt_jax.pretraining import train_step as ts

  model = HTT.create(ModelConfig(dim=24, num_heads=2, mlp_ratio=2.0, image_size=32, optical_encoder_depth=1,
                                 taxel_encoder_depth=1, trunk_depth=1, decoder_depth=1, predictor_depth=1),
                     ("xela", "dtact9"), (("xela", "dtact9"),))
  params = jax.jit(model.init)(jax.random.key(0))
  rng = np.random.default_rng(0)
  x = {s: rng.normal(size=(3,) + model.window_shape(s)).astype(np.float32) for s in ("xela", "dtact9")}
  h = jax.tree.map(np.asarray, jax.jit(lambda xs: ts.full_pass(model, params, xs))(x))
  step_loss = jax.jit(lambda xs: ts.align_losses(model, params, xs, jax.random.key(7)))
  for k, (src, tgt) in enumerate(model.ordered_pairs()):
    z_v, target, keep, mask = inspect.masked_targets(model, params, tgt, x[tgt], h[tgt],
                                                     jax.random.fold_in(jax.random.key(7), k))
    errors = inspect.predictor_errors(model, params, src, tgt, h[src], z_v, target, keep, mask)
    assert errors.shape == (3, 3)
    for q in range(3):
      for c in range(3):
        want = step_loss({src: x[src][q:q + 1], tgt: x[tgt][c:c + 1]})[f"{src}->{tgt}"]
        np.testing.assert_allclose(errors[q, c], want, rtol=1e-5, err_msg=f"{src}->{tgt} q={q} c={c}")
    assert len(np.unique(np.round(errors, 6))) > 1  # the error depends on the pair


@pytest.mark.slow  # a tiny pretraining and three inspect runs through the CLI: ~2.5 min
@pytest.mark.parametrize("bad", ["backbone", "data"])
def test_a_folder_that_is_neither_ends_with_one_line_naming_it(bad, workdir, tiny_dataset, tmp_path):
  empty = tmp_path / "empty"
  empty.mkdir()
  backbone, data = (empty, tiny_dataset) if bad == "backbone" else (workdir / "backbone", empty)
  proc = _inspect_cli("--backbone", backbone, "--data", data, "--out", tmp_path / "out")
  assert proc.returncode != 0
  assert "Traceback" not in proc.stderr
  lines = proc.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("inspect: ") and str(empty) in lines[0], proc.stderr
