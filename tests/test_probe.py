"""Probe runs end to end (files, per-seed metrics, pictures) and finetuning learns a learnable task."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from data_pipelines.store import hpt_store
from experiments.configs import htt_tiny
from experiments.evaluation.probe import run as probes
from experiments.evaluation.probe.data import Fold, TaskData
from experiments.evaluation.probe.heads import Task
from experiments.evaluation.probe.train import ProbeConfig, default_config, finetune
from htt_jax.model.htt import ModelConfig
from tests.conftest import REPO
from tests.test_encode import make_backbone

TINY_CONFIG = str(REPO / "experiments" / "configs" / "htt_tiny.py")
# One finetune configuration for every test here: its jitted step compiles once.
FINETUNE = ProbeConfig(mode="finetune", steps=40, batch_size=16, lr=1e-3, warmup_steps=4)


def test_linear_probe_end_to_end_with_seeds(tiny_dataset, tmp_path):
  cfg = default_config("linear", steps=50)
  result = probes.run_probe("scratch", tiny_dataset, "classification", "xela", "linear", [0, 1],
                            tmp_path / "lin", cfg=cfg, scratch_config=TINY_CONFIG, log=None)
  saved = json.loads((tmp_path / "lin" / "result.json").read_text())
  assert saved["summary"]["accuracy"]["values"] == [r["accuracy"] for r in saved["per_seed"]]
  assert len(saved["per_seed"]) == 2 and saved["method"] == "Scratch"
  n_test = saved["data"]["test_windows"]
  for r in saved["per_seed"]:
    cm = np.asarray(r["confusion"])
    assert cm.shape == (20, 20) and cm.sum() == n_test
    assert r["accuracy"] == pytest.approx(100 * np.trace(cm) / n_test)
  # Scratch re-initialises the backbone per seed: the seeds' random features differ.
  assert saved["per_seed"][0]["confusion"] != saved["per_seed"][1]["confusion"]
  assert (tmp_path / "lin" / "confusion.png").stat().st_size > 0
  assert "top-1 accuracy" in (tmp_path / "lin" / "result.md").read_text()
  assert result["data"]["train_windows"] > 0


def test_raw_signal_baseline_probes_the_stored_statistics(tiny_dataset):
  from experiments.evaluation import raw_features
  from experiments.evaluation.probe.data import load_task

  data = load_task(tiny_dataset, "force", "xela", image_size=None)
  method = probes.raw_method()
  feats = method.features(data, "train")
  store = hpt_store.open_dataset(tiny_dataset)
  np.testing.assert_array_equal(feats, raw_features.stored_features(store, "xela", data.train.window_ids))
  result, _ = probes.probe(method, data, default_config("linear", steps=50), [0], log=None)
  assert result["method"] == "Raw" and result["model"] is None and result["summary"]["mae_3d"]["mean"] > 0
  with pytest.raises(ValueError, match="linear probes only"):
    probes.probe(method, data, FINETUNE, [0], log=None)


def test_finetune_force_probe_of_a_backbone(tiny_dataset, tmp_path):
  bb_dir = tmp_path / "bb"
  backbone = make_backbone(tiny_dataset, bb_dir)
  before = np.asarray(backbone.params["trunk"]["block0"]["mlp"]["fc1"]["kernel"]).copy()
  result = probes.run_probe(str(bb_dir), tiny_dataset, "force", "xela", "finetune", [0], tmp_path / "ft",
                            cfg=FINETUNE, log=None)
  m = result["per_seed"][0]
  assert m["mae_3d"] == pytest.approx((m["mae_x"] + m["mae_y"] + m["mae_z"]) / 3)
  assert m["mae_normal"] == m["mae_z"] and m["mae_shear"] == pytest.approx((m["mae_x"] + m["mae_y"]) / 2)
  assert (tmp_path / "ft" / "force_scatter.png").stat().st_size > 0
  # Finetuning trains copies: the loaded backbone is as it was (the step donates its inputs).
  np.testing.assert_array_equal(before, np.asarray(backbone.params["trunk"]["block0"]["mlp"]["fc1"]["kernel"]))
  with pytest.raises(KeyError, match="experiments.adapt"):
    probes.backbone_method(backbone, "gelsight", "bb")


def test_finetuning_learns_a_learnable_task(tiny_dataset):
  """Labels = which half of the taxels is pressed harder: finetuned E_i + T + head must learn it."""
  rng = np.random.default_rng(0)
  n = 192
  x = rng.normal(size=(n, 20, 48)).astype(np.float32)
  y = rng.integers(0, 2, n).astype(np.int32)
  x[:, :, :24] += np.where(y == 1, 1.0, -1.0)[:, None, None]
  data = TaskData(sensor="xela", task=Task("classification", 20),
                  train=Fold(x[:128], y[:128], np.arange(128)), test=Fold(x[128:], y[128:], np.arange(64)),
                  class_names=tuple(map(str, range(20))), data_dir="synthetic",
                  norm_stats=(np.zeros(48), np.ones(48)))
  store = hpt_store.open_dataset(tiny_dataset)
  method = probes.scratch_method(ModelConfig.from_config(htt_tiny.get_config().model),
                                 store.sensor_specs["xela"])
  run = finetune(method.model, method.params_for_seed(0), data, FINETUNE, seed=0)
  assert run["train_loss_last"] < 0.5 * run["train_loss_first"]
  assert run["metrics"]["accuracy"] >= 90.0


def test_linear_probe_head_folds_the_standardisation_for_lp_ft():
  """LP-FT starts from the probe: its raw-feature head must predict what the probe predicts."""
  from experiments.evaluation.probe.heads import LinearHead
  from experiments.evaluation.probe.train import train_linear
  rng = np.random.default_rng(1)
  feats = rng.normal(3.0, 2.0, size=(96, 8)).astype(np.float32)
  y = (feats[:, 0] > 3.0).astype(np.int32)
  data = TaskData(sensor="xela", task=Task("classification", 3),
                  train=Fold(np.zeros((64, 1)), y[:64], np.arange(64)),
                  test=Fold(np.zeros((32, 1)), y[64:], np.arange(32)), class_names=("a", "b", "c"),
                  data_dir="synthetic", norm_stats=(np.zeros(1), np.ones(1)))
  run = train_linear(data, feats[:64], feats[64:],
                     default_config("linear", steps=200, lr=3e-2, weight_decay_grid=()), seed=0)
  logits = np.asarray(LinearHead(3).apply({"params": run["head"]}, feats[64:]))
  np.testing.assert_array_equal(logits.argmax(-1), run["y_pred"])
  assert run["metrics"]["accuracy"] > 80.0


def _overfittable_task(rng, n_train=32, n_eval=300, dim=64):
  """Binary labels from feature 0 (with 15 % label noise) among 63 noise features: a weakly
  regularised head on 32 windows memorises noise; decay helps it."""
  feats = rng.normal(size=(n_train + 2 * n_eval, dim)).astype(np.float32)
  y = ((feats[:, 0] > 0) ^ (rng.random(len(feats)) < 0.15)).astype(np.int32)
  folds = [Fold(np.zeros((n, 1)), y[a:a + n], np.arange(n))
           for a, n in ((0, n_train), (n_train, n_eval), (n_train + n_eval, n_eval))]
  data = TaskData(sensor="xela", task=Task("classification", 2), train=folds[0], test=folds[2],
                  class_names=("a", "b"), data_dir="synthetic", norm_stats=(np.zeros(1), np.ones(1)),
                  val=folds[1])
  return data, feats[:n_train], feats[n_train:n_train + n_eval], feats[n_train + n_eval:]


def test_linear_probe_selects_the_weight_decay_with_the_best_validation_score():
  from experiments.evaluation.probe.train import train_linear
  data, ftr, fval, fte = _overfittable_task(np.random.default_rng(3))
  grid = (1e-4, 1.0, 30.0)
  cfg = default_config("linear", steps=300, lr=3e-2, weight_decay_grid=grid)
  # Each decay alone, scored on the validation fold (posed as the test fold) and on the test fold.
  as_val = dataclasses.replace(data, test=data.val)
  val_scores = [train_linear(as_val, ftr, fval, dataclasses.replace(cfg, weight_decay=wd,
                                                                    weight_decay_grid=()), 0)
                ["metrics"]["accuracy"] for wd in grid]
  assert max(val_scores) - min(val_scores) > 2.0  # the choice matters on this task
  best = grid[int(np.argmax(val_scores))]
  run = train_linear(data, ftr, fte, cfg, seed=0, feats_val=fval)
  assert run["weight_decay"] == best and run["val_metric"] == max(val_scores)
  alone = train_linear(data, ftr, fte, dataclasses.replace(cfg, weight_decay=best, weight_decay_grid=()), 0)
  assert run["metrics"] == alone["metrics"]
  np.testing.assert_array_equal(run["y_pred"], alone["y_pred"])


def test_linear_probe_without_a_validation_fold_uses_the_configured_weight_decay():
  from experiments.evaluation.probe.train import train_linear
  data, ftr, _, fte = _overfittable_task(np.random.default_rng(4))
  cfg = default_config("linear", steps=50, weight_decay=1.0, weight_decay_grid=(1e-4, 30.0))
  run = train_linear(dataclasses.replace(data, val=None), ftr, fte, cfg, seed=0)
  alone = train_linear(data, ftr, fte, dataclasses.replace(cfg, weight_decay_grid=()), seed=0)
  assert run["weight_decay"] == 1.0 and "val_metric" not in run
  np.testing.assert_array_equal(run["y_pred"], alone["y_pred"])


def _symmetries(v):
  """The 8 images of a window [T, H, W, C] under the square's symmetries."""
  turns = [np.rot90(v, k, axes=(1, 2)) for k in range(4)]
  return turns + [t[:, :, ::-1] for t in turns]


def test_dihedral_shows_each_window_under_one_of_the_eight_symmetries():
  from data_pipelines.augment import dihedral
  rng = np.random.default_rng(0)
  x = rng.normal(size=(64, 2, 4, 4, 3)).astype(np.float32)
  out = dihedral(x, np.random.default_rng(1))
  seen = set()
  for a, b in zip(x, out):
    match = [k for k, s in enumerate(_symmetries(a)) if np.array_equal(s, b)]
    assert len(match) == 1  # the 8 are distinct for a random window
    seen.add(match[0])
  assert seen == set(range(8))


def test_augment_transforms_optical_label_invariant_windows_only(tiny_dataset):
  from experiments.evaluation.probe.data import load_task
  from experiments.evaluation.probe.train import augments
  aug = dataclasses.replace(FINETUNE, steps=4, augment="dihedral")
  plain = dataclasses.replace(aug, augment="none")
  from htt_jax import sensors

  def store_spec(optical):
    return sensors.get("gsmini") if optical else sensors.get("xela")
  for task, optical, expect in [("classification", True, True), ("slip", True, True),
                                ("force", True, False), ("force", False, False),
                                ("classification", False, True)]:
    assert augments(Task(task, 3), store_spec(optical), aug) is expect
  assert not augments(Task("classification", 20), store_spec(True), plain)
  with pytest.raises(ValueError, match="augment"):
    ProbeConfig(augment="mixup")
  store = hpt_store.open_dataset(tiny_dataset)
  model_cfg = ModelConfig.from_config(htt_tiny.get_config().model)
  for sensor, task, changes in (("gsmini", "classification", True), ("xela", "classification", True),
                                ("xela", "force", False)):
    data = load_task(tiny_dataset, task, sensor, image_size=model_cfg.image_size)
    method = probes.scratch_method(model_cfg, store.sensor_specs[sensor])
    a = finetune(method.model, method.params_for_seed(0), data, aug, seed=0)
    b = finetune(method.model, method.params_for_seed(0), data, plain, seed=0)
    assert a["augmented"] is changes and not b["augmented"]
    same = all(np.array_equal(u, v) for u, v in zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"])))
    assert same is not changes


def test_taxel_dihedral_turns_the_grid_and_each_taxels_vector_together():
  """A field pulled towards a point p (normal load peaked at p, each taxel's (x, y) pointing at
  p) must map to the same field about g(p) for g one of the square's 8 symmetries."""
  from data_pipelines.augment import taxel_dihedral
  n = 5
  pos = np.stack(np.meshgrid(np.arange(n) - 2.0, np.arange(n) - 2.0, indexing="xy"), -1).reshape(-1, 2)

  def field(p):  # [T=2, 3 * n * n] in x along columns, y along rows; channel 3 * (n * row + col) + axis
    d = p[None] - pos
    v = np.concatenate([d, np.exp(-(d ** 2).sum(-1, keepdims=True))], -1)
    return np.stack([v, 2 * v]).reshape(2, -1)

  rot, mirror = np.array([[0.0, 1.0], [-1.0, 0.0]]), np.diag([-1.0, 1.0])
  group = [np.linalg.matrix_power(rot, k) for k in range(4)]
  group += [mirror @ g for g in group]
  rng = np.random.default_rng(0)
  mean, std = rng.normal(size=3 * n * n), rng.uniform(0.5, 2.0, size=3 * n * n)
  p = np.array([1.3, -0.4])
  x = np.stack([(field(p) - mean) / std] * 64).astype(np.float32)
  out = taxel_dihedral(x, n, (mean, std), np.random.default_rng(1)) * std + mean
  seen = set()
  for w in out:
    match = [k for k, g in enumerate(group) if np.allclose(w, field(g @ p), atol=1e-4)]
    assert len(match) == 1
    seen.add(match[0])
  assert seen == set(range(8))


def test_meanstd_pool_reads_the_mean_and_std_over_tokens_in_linear_and_finetune(tiny_dataset, tmp_path):
  from experiments.evaluation.probe.train import pooled_features
  from htt_jax.encode import embed_preprocessed

  bb = make_backbone(tiny_dataset, tmp_path / "bb")
  x = np.random.default_rng(0).normal(size=(21,) + bb.model.window_shape("xela")).astype(np.float32)
  tokens = embed_preprocessed(bb.model, bb.params, "xela", x, pool=False)
  feats = pooled_features(bb.model, bb.params, "xela", x, batch=2, pool="meanstd")
  np.testing.assert_allclose(feats, np.concatenate([tokens.mean(1), tokens.std(1)], -1), atol=1e-5)
  np.testing.assert_allclose(pooled_features(bb.model, bb.params, "xela", x, batch=2), feats[:, :bb.model.config.dim],
                             atol=1e-5)
  data = TaskData(sensor="xela", task=Task("classification", 20), train=Fold(x[:16], np.arange(16) % 2, np.arange(16)),
                  test=Fold(x[16:], np.arange(5) % 2, np.arange(5)), class_names=tuple(map(str, range(20))),
                  data_dir="synthetic", norm_stats=(np.zeros(48), np.ones(48)))
  run = finetune(bb.model, bb.params, data, dataclasses.replace(FINETUNE, steps=3, pool="meanstd"), seed=0)
  assert run["params"]["head"]["hidden"]["kernel"].shape[0] == 2 * bb.model.config.dim
  with pytest.raises(ValueError, match="pool.*'max'"):
    ProbeConfig(pool="max")


def _press_task(n_train=128, n_val=64, n_test=64):
  """Force = how hard half of Xela's channels are pressed (learnable in a few dozen steps)."""
  rng = np.random.default_rng(0)
  n = n_train + n_val + n_test
  x = rng.normal(size=(n, 20, 48)).astype(np.float32)
  press = rng.normal(size=n).astype(np.float32)
  x[:, :, :24] += press[:, None, None]
  y = np.stack([press, -press, 2 * press], 1)
  folds = [Fold(x[a:a + k], y[a:a + k], np.arange(k))
           for a, k in ((0, n_train), (n_train, n_val), (n_train + n_val, n_test))]
  return TaskData(sensor="xela", task=Task("force", 3), train=folds[0], test=folds[2],
                  class_names=(), data_dir="synthetic", norm_stats=(np.zeros(48), np.ones(48)),
                  val=folds[1])


def test_finetune_candidates_are_the_grid_pairs_that_train_differently(tiny_dataset):
  from experiments.evaluation.probe.train import finetune_candidates
  specs = hpt_store.open_dataset(tiny_dataset).sensor_specs
  cfg = dataclasses.replace(FINETUNE, augment_grid=("none", "dihedral"), lr_grid=(1e-4, 3e-4))
  cands = finetune_candidates(Task("classification", 20), specs["gsmini"], cfg)
  assert [(c.augment, c.lr) for c in cands] == [("none", 1e-4), ("none", 3e-4),
                                                ("dihedral", 1e-4), ("dihedral", 3e-4)]
  assert all(c.augment_grid == () and c.lr_grid == () for c in cands)
  # Force windows are never transformed: the augmentation axis collapses.
  assert [(c.augment, c.lr) for c in finetune_candidates(Task("force", 3), specs["gsmini"], cfg)] == [
      ("none", 1e-4), ("none", 3e-4)]
  assert finetune_candidates(Task("force", 3), specs["gsmini"], FINETUNE) == [FINETUNE]
  with pytest.raises(ValueError, match="weight_decay_grid"):
    default_config("linear", lr_grid=(1e-3,))
  with pytest.raises(ValueError, match="augment_grid"):
    dataclasses.replace(FINETUNE, augment_grid=("mixup",))


def test_finetuning_selects_the_learning_rate_on_the_validation_fold(tiny_dataset):
  """A grid of a learning rate that cannot learn in 40 steps and one that can: the first seed
  trains both, the validation fold picks the one that learns, and every seed runs it."""
  data = _press_task()
  store = hpt_store.open_dataset(tiny_dataset)
  method = probes.scratch_method(ModelConfig.from_config(htt_tiny.get_config().model),
                                 store.sensor_specs["xela"])
  cfg = dataclasses.replace(FINETUNE, lr_grid=(1e-8, 1e-3))
  result, _ = probes.probe(method, data, cfg, [0, 1], log=None)
  sel = result["selection"]
  assert sel["chosen"] == {"augment": "none", "lr": 1e-3} and sel["seed"] == 0
  vals = {c["lr"]: c["val"] for c in sel["candidates"]}
  assert vals[1e-3] < 0.5 * vals[1e-8]
  assert [r["lr"] for r in result["per_seed"]] == [1e-3, 1e-3]
  # Seed 0 reports the chosen candidate's run.
  assert result["per_seed"][0]["mae_3d"] == sel["candidates"][1]["test"]
  # Without a validation fold the configured lr runs and nothing is selected.
  plain, _ = probes.probe(method, dataclasses.replace(data, val=None),
                          dataclasses.replace(cfg, lr=1e-8), [0], log=None)
  assert plain["selection"] is None and plain["per_seed"][0]["lr"] == 1e-8
  assert plain["per_seed"][0]["mae_3d"] == sel["candidates"][0]["test"]
