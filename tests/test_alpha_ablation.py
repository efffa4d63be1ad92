"""benchmarks.alpha_ablation's bookkeeping and benchmarks.readout's feature-set selection and random inits (the
pretraining and probing they drive are tested in test_pretrain / test_probe)."""

import pytest

from benchmarks import alpha_ablation, readout


def test_overrides_parse_as_literals_or_strings():
  assert alpha_ablation.parse_set(["mae_norm_pix_families=()", "optim.peak_lr=1e-3", "data.preset=small"]) == [
      ("mae_norm_pix_families", ()), ("optim.peak_lr", 1e-3), ("data.preset", "small")]
  with pytest.raises(ValueError, match="KEY=VALUE"):
    alpha_ablation.parse_set(["mae_tube_masking"])


def _cell(mean):
  return {"mean": mean, "std": 0.0}


def test_summary_is_mean_and_std_over_pretraining_seeds_and_the_table_shows_them():
  runs = {"0": {"0": {"linear": {"classification/xela": _cell(10.0)}},
                "1": {"linear": {"classification/xela": _cell(14.0)}}},
          "0.1": {"0": {"linear": {"classification/xela": _cell(12.0)}}}}
  summary = alpha_ablation.summarise(runs, "linear")
  assert summary["0"]["classification/xela"] == pytest.approx((12.0, 2.8284271))
  assert summary["0.1"]["classification/xela"] == (12.0, 0.0)
  res = {"config": "c.py", "data": "d", "seeds": [0, 1], "random": {"classification/xela": _cell(9.0)},
         "summary": {"linear": summary}}
  text = alpha_ablation.table(res)
  assert "| random init | 9 |" in text and "| 0 | 12 ± 2.8 |" in text and "| 0.1 | 12 ± 0 |" in text


def test_readout_rejects_an_unknown_feature_set_naming_it():
  with pytest.raises(ValueError, match="backbone/avg"):
    readout.run("/nonexistent", "/nonexistent", ["xela"], ["classification"], [0], sets=["backbone/avg"])


def test_readout_averages_random_weights_over_several_initialisations(tiny_dataset, tmp_path):
  import numpy as np

  from tests.test_encode import make_backbone
  make_backbone(tiny_dataset, tmp_path / "bb")
  res = readout.run(tiny_dataset, tmp_path / "bb", ["xela"], ["classification"], [0, 1],
                    sets=["backbone/mean", "random/mean"], log=lambda s: None, random_inits=2)
  cell = res["results"]["classification/xela"]
  assert len(cell["backbone/mean"]["values"]) == 2 and "init_means" not in cell["backbone/mean"]
  rnd = cell["random/mean"]
  assert len(rnd["values"]) == 4 and len(rnd["init_means"]) == 2 and res["random_inits"] == 2
  assert rnd["mean"] == np.mean(rnd["values"])
  assert rnd["init_means"] == [np.mean(rnd["values"][:2]), np.mean(rnd["values"][2:])]


def test_finetune_returns_the_headline_mean_and_std(tiny_dataset, tmp_path):
  from htt_jax.backbone import load_backbone
  from tests.test_encode import make_backbone
  make_backbone(tiny_dataset, tmp_path / "bb")
  mean, std = alpha_ablation.finetune(load_backbone(tmp_path / "bb"), tmp_path / "bb", tiny_dataset,
                                      "xela", "classification", steps=2)
  assert isinstance(mean, float) and isinstance(std, float) and 0.0 <= mean <= 100.0 and std >= 0.0


def test_readouts_pool_the_same_tokens_the_probes_embed(tiny_dataset, tmp_path):
  import numpy as np

  from htt_jax.backbone import load_backbone
  from htt_jax.encode import embed_preprocessed
  from htt_jax.model import tokenizers
  from tests.test_encode import make_backbone
  make_backbone(tiny_dataset, tmp_path / "bb")
  bb = load_backbone(tmp_path / "bb")
  x = np.random.default_rng(0).normal(size=(3,) + bb.model.window_shape("xela")).astype(np.float32)
  tokens = embed_preprocessed(bb.model, bb.params, "xela", x, pool=False)
  feats = readout.readouts(bb.model, bb.params, "xela", x, batch=2)
  np.testing.assert_allclose(feats["mean"], tokens.mean(1), atol=1e-5)
  np.testing.assert_allclose(feats["meanstd"], np.concatenate([tokens.mean(1), tokens.std(1)], -1), atol=1e-5)
  np.testing.assert_allclose(feats["meanmax"][:, tokens.shape[-1]:], tokens.max(1), atol=1e-5)
  proj = bb.params["encoders"]["xela"]["patch_embed"]
  patches = np.asarray(tokenizers.patchify(bb.model.spec("xela"), x))
  np.testing.assert_allclose(feats["embed"], patches.mean(1) @ np.asarray(proj["kernel"]) + np.asarray(proj["bias"]),
                             rtol=1e-4, atol=1e-4)


def test_fit_ridge_recovers_a_linear_map_and_picks_lambda_on_val():
  import numpy as np

  rng = np.random.default_rng(0)
  w = rng.normal(size=(6, 3))
  f = rng.normal(size=(300, 6)) * np.array([1, 10, 0.1, 1, 5, 2]) + 3.0  # unstandardised features
  y = f @ w + 7.0
  pred, lam = readout.fit_ridge(f[:200], y[:200], f[200:250], y[200:250], f[250:], lambdas=(1e-6, 1e3))
  assert lam == 1e-6  # a noise-free map: the val fold prefers no shrinkage
  np.testing.assert_allclose(pred, y[250:], rtol=1e-4, atol=1e-4)
  noise = rng.normal(size=(300, 3))  # targets unrelated to the features: shrink to the mean
  _, lam = readout.fit_ridge(f[:200], noise[:200], f[200:250], noise[200:250], f[250:], lambdas=(1e-6, 1e6))
  assert lam == 1e6


def test_readout_ridge_probe_refuses_what_it_cannot_read(tiny_dataset, tmp_path):
  from tests.test_encode import make_backbone
  make_backbone(tiny_dataset, tmp_path / "bb")
  for task, match in (("classification", "regression task"), ("force", "val fold")):  # the tiny store has none
    with pytest.raises(ValueError, match=match):
      readout.run(tiny_dataset, tmp_path / "bb", ["xela"], [task], [0], sets=["backbone/mean"],
                  log=lambda s: None, probe="ridge")


def test_readout_compare_averages_seeds_and_signs_the_gap_by_the_metric():
  def cell(metric, value):
    return {"metric": metric, "mean": value}

  seeds = [{"results": {"classification/xela": {"backbone/mean": cell("accuracy", v)},
                        "force/xela": {"backbone/mean": cell("mae_3d", f)}}} for v, f in ((10.0, 1.0), (14.0, 1.2))]
  rnd = {"results": {"classification/xela": {"random/mean": cell("accuracy", 8.0),
                                             "backbone/mean": cell("accuracy", 99.0)},  # not a seed
                     "force/xela": {"random/mean": cell("mae_3d", 1.5)}}}
  table = readout.compare(seeds, [rnd])
  assert "| classification/xela | mean | 12.0 ± 2.8 (2) | 8.0 ± 0.0 | +4.0 |" in table
  assert "| force/xela | mean | 1.100 ± 0.141 (2) | 1.500 ± 0.000 | +0.400 |" in table  # lower error: positive gap


def test_ridge_probe_reports_every_force_axis():
  from types import SimpleNamespace

  import numpy as np

  rng = np.random.default_rng(1)
  folds = {k: SimpleNamespace(y=rng.normal(size=(n, 3))) for k, n in (("train", 120), ("val", 40), ("test", 40))}
  mix = rng.normal(size=(3, 8))
  feats = {k: f.y @ mix + 0.01 * rng.normal(size=(len(f.y), 8)) for k, f in folds.items()}  # force, linearly
  data = SimpleNamespace(task=SimpleNamespace(name="force"), sensor="xela", **folds)
  res = readout.probe_features(data, feats, [0], probe="ridge")
  assert res["metric"] == "mae_3d" and res["mean"] == res["metrics"]["mae_3d"] < 0.05
  assert {"mae_x", "mae_y", "mae_z", "mae_shear", "mae_normal"} <= set(res["metrics"])


def test_depth_features_end_where_the_readouts_do(tiny_dataset, tmp_path):
  """readout_depth's first, encoder, last-block and final depths are readout's embed, encoder,
  prenorm and mean read-outs of the same windows; meanstd appends the std over tokens."""
  import numpy as np

  from benchmarks import readout_depth
  from htt_jax.backbone import load_backbone
  from tests.test_encode import make_backbone
  make_backbone(tiny_dataset, tmp_path / "bb")
  bb = load_backbone(tmp_path / "bb")
  x = np.random.default_rng(0).normal(size=(3,) + bb.model.window_shape("xela")).astype(np.float32)
  depth = readout_depth.depth_features(bb.model, bb.params, "xela", x, batch=2)
  ref = readout.readouts(bb.model, bb.params, "xela", x, batch=2)
  last = f"t{bb.model.config.trunk_depth - 1}"
  for d, r in (("embed", "embed"), ("enc", "encoder"), (last, "prenorm"), ("final", "mean")):
    np.testing.assert_allclose(depth[f"{d}/mean"], ref[r], rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(depth["final/meanstd"], ref["meanstd"], rtol=1e-4, atol=1e-4)
  assert {f"t{i}/mean" for i in range(bb.model.config.trunk_depth)} <= set(depth)


def test_ridge_classify_separates_separable_classes_and_picks_lambda_on_val():
  import numpy as np

  rng = np.random.default_rng(0)
  y = rng.integers(0, 4, size=400)
  f = np.eye(4)[y] @ rng.normal(size=(4, 10)) * 3 + 0.1 * rng.normal(size=(400, 10))
  pred, lam = readout.ridge_classify(f[:250], y[:250], f[250:300], y[250:300], f[300:], 4)
  assert (pred == y[300:]).all() and lam in readout.RIDGE_LAMBDAS
  noise = rng.integers(0, 4, size=400)  # labels unrelated to the features: no fit beats chance much
  pred, _ = readout.ridge_classify(f[:250], noise[:250], f[250:300], noise[250:300], f[300:], 4)
  assert np.mean(pred == noise[300:]) < 0.45


def test_target_parts_are_the_summary_heads_targets_of_the_whole_window():
  import dataclasses

  import jax.numpy as jnp
  import numpy as np

  from experiments.configs import htt_tiny
  from htt_jax.model import tokenizers
  from htt_jax.model.htt import HTT, ModelConfig, all_ids
  cfg = htt_tiny.get_config()
  config = dataclasses.replace(ModelConfig.from_config(cfg.model), summary_heads=True,
                               summary_texture="visible", summary_image_power=True)
  model = HTT.create(config, cfg.sensors, cfg.pairs)
  for sensor in ("gsmini", "xela"):
    spec = model.spec(sensor)
    x = np.random.default_rng(0).normal(size=(3,) + model.window_shape(sensor)).astype(np.float32)
    parts = readout.target_parts(spec, config.image_size, x, batch=2)
    patches = tokenizers.patchify(spec, jnp.asarray(x))
    expected = model.summary_targets(sensor, patches, all_ids(3, patches.shape[1]), patches)
    names = ["levels", "texture", "power"] if spec.is_optical else ["levels", "texture"]
    assert sorted(parts) == sorted(names)
    got = np.concatenate([parts[k] for k in names], axis=1)
    np.testing.assert_allclose(got, np.concatenate([np.asarray(e) for e in expected], axis=1), rtol=1e-5, atol=1e-5)


def test_masked_readout_pools_only_the_tokens_its_masks_keep(tiny_dataset, tmp_path):
  import jax
  import jax.numpy as jnp
  import numpy as np

  from htt_jax.backbone import load_backbone
  from htt_jax.encode import sensor_params, single_sensor_model
  from htt_jax.model import tokenizers
  from tests.test_encode import make_backbone
  make_backbone(tiny_dataset, tmp_path / "bb")
  bb = load_backbone(tmp_path / "bb")
  model, params, spec = single_sensor_model(bb.model, "xela"), sensor_params(bb.params, "xela"), bb.model.spec("xela")
  x = np.random.default_rng(0).normal(size=(2,) + bb.model.window_shape("xela")).astype(np.float32)
  pooled = readout.masked_pool(model, params, "xela", jnp.asarray(x), draws=1)
  patches = np.asarray(tokenizers.patchify(spec, jnp.asarray(x)))
  keep, _ = tokenizers.random_masking(jax.random.key(0), 2, patches.shape[1], spec.mae_mask_ratio)
  kept = np.zeros(patches.shape[:2], bool)
  kept[np.arange(2)[:, None], np.asarray(keep)] = True
  for change, same in ((~kept, True), (kept, False)):
    other = patches.copy()
    other[change] += 3.0
    x2 = tokenizers.unpatchify(spec, jnp.asarray(other), x.shape[1:])
    moved = readout.masked_pool(model, params, "xela", x2, draws=1)
    assert np.allclose(moved, pooled, atol=1e-5) == same
  assert readout.readouts(bb.model, bb.params, "xela", x, batch=2, masked=True)["masked"].shape == pooled.shape
  assert "masked" not in readout.readouts(bb.model, bb.params, "xela", x, batch=2)


def test_ridge_r2_is_one_for_a_linear_target_and_near_zero_for_an_unrelated_one():
  import numpy as np

  rng = np.random.default_rng(0)
  f = rng.normal(size=(600, 8))
  linear = f @ rng.normal(size=(8, 4)) + 2.0
  folds = (slice(0, 400), slice(400, 500), slice(500, 600))
  args = lambda y: [a[s] for s in folds for a in (f, y)]  # noqa: E731  (train, val, test pairs)
  tr_f, tr_y, va_f, va_y, te_f, te_y = args(linear)
  assert readout.ridge_r2(tr_f, tr_y, va_f, va_y, te_f, te_y) > 0.999
  tr_f, tr_y, va_f, va_y, te_f, te_y = args(rng.normal(size=(600, 4)))
  assert abs(readout.ridge_r2(tr_f, tr_y, va_f, va_y, te_f, te_y)) < 0.1
  half = np.concatenate([linear[:, :2] / linear[:, :2].std(0), rng.normal(size=(600, 2))], 1)  # half its variance held
  tr_f, tr_y, va_f, va_y, te_f, te_y = args(half)
  assert 0.4 < readout.ridge_r2(tr_f, tr_y, va_f, va_y, te_f, te_y) < 0.6


def test_target_slices_split_a_taxel_texture_into_its_sorted_loads_and_vibration():
  import jax.numpy as jnp
  import numpy as np

  from htt_jax import sensors
  from htt_jax.model import summaries, tokenizers
  spec = sensors.get("xela")
  x = np.random.default_rng(1).normal(size=(5, 20, spec.channels)).astype(np.float32)
  parts = readout.target_parts(spec, None, x, batch=4)
  sl = readout.target_slices(spec, parts)
  z = np.sort(x.mean(1)[:, 2::3], axis=1)  # the normal axis of every taxel, sorted
  np.testing.assert_allclose(sl["sorted_z"], z, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(sl["vibration"], x.std(1), rtol=1e-4, atol=1e-5)
  shape = summaries.load_shape(tokenizers.patchify(spec, jnp.asarray(x)), spec)
  np.testing.assert_allclose(sl["load_shape"], shape, rtol=1e-4, atol=1e-5)
  assert sl["sorted"].shape == (5, spec.channels) and set(sl) >= {"levels", "texture"}
  optical = sensors.get("gsmini")
  assert readout.target_slices(optical, {"levels": z, "texture": z}).keys() == {"levels", "texture"}


def test_readout_target_r2_refuses_a_split_without_a_val_fold_naming_it(tiny_dataset, tmp_path):
  from experiments.evaluation.probe.data import load_task
  from tests.test_encode import make_backbone
  make_backbone(tiny_dataset, tmp_path / "bb")
  assert load_task(tiny_dataset, "classification", "xela", image_size=None).val is None  # the tiny store has none
  with pytest.raises(ValueError, match="--target_r2 chooses lambda on the val fold; 'xela' classification"):
    readout.run(tiny_dataset, tmp_path / "bb", ["xela"], ["classification"], [0], sets=["backbone/mean"],
                log=lambda s: None, target_r2=True)
