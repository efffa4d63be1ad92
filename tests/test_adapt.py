"""New sensors: adaptation against the frozen trunk (bitwise unchanged) and zero-shot reuse."""

import jax
import numpy as np
import pytest

import htt_jax
from data_pipelines.store import hpt_store
from experiments.evaluation import adapt
from htt_jax.backbone import load_backbone
from tests.test_encode import make_backbone


@pytest.fixture(scope="module")
def base_path(tiny_dataset, tmp_path_factory):
  path = tmp_path_factory.mktemp("adapt") / "base"
  make_backbone(tiny_dataset, path, seed=3)
  return path


def _leaves(tree):
  return jax.tree_util.tree_flatten_with_path(tree)[0]


def test_adaptation_trains_a_new_encoder_and_leaves_the_trunk_bitwise_unchanged(tiny_dataset, base_path,
                                                                                  tmp_path):
  cfg = adapt.AdaptConfig(steps=4, batch_size=4, lr=1e-3, warmup_steps=1, log_every=2)
  out = adapt.run_adapt(base_path, "gelsight", tiny_dataset, tmp_path / "adapted", cfg,
                        log=lambda *a: None)
  new = load_backbone(out)
  original = load_backbone(base_path)
  assert set(new.params["encoders"]) == set(original.params["encoders"]) | {"gelsight"}
  for (path, a), (_, b) in zip(_leaves(original.params["trunk"]), _leaves(new.params["trunk"])):
    assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b)), path
  for s in original.params["encoders"]:
    for (path, a), (_, b) in zip(_leaves(original.params["encoders"][s]),
                                 _leaves(new.params["encoders"][s])):
      assert np.array_equal(np.asarray(a), np.asarray(b)), (s, path)
  # The new encoder was trained: it differs from its initialisation with the same seed.
  model = adapt.with_sensor(original.model, new.model.spec("gelsight"))
  init, _ = jax.jit(lambda k: adapt.init_new_sensor(model, "gelsight", k))(jax.random.key(cfg.seed))
  changed = [not np.array_equal(np.asarray(a), np.asarray(b))
             for (_, a), (_, b) in zip(_leaves(init), _leaves(new.params["encoders"]["gelsight"]))]
  assert all(changed)
  store = hpt_store.open_dataset(tiny_dataset)
  np.testing.assert_array_equal(new.norm_stats["gelsight"][0], store.norm_stats["gelsight"][0])
  assert (tmp_path / "adapted" / "adaptation" / "metrics.json").is_file()
  assert (tmp_path / "adapted" / "adaptation" / "reconstructions.png").is_file()
  # The adapted backbone embeds the new sensor's raw windows.
  w = store.read_window(int(store.windows("force", "test", ["gelsight"])[0]), ["gelsight"])
  assert htt_jax.encode(new, "gelsight", w).shape == (new.model.config.dim,)


def test_zero_shot_reuses_an_encoder_and_refuses_an_incompatible_one(tiny_dataset, base_path, tmp_path):
  out = adapt.run_adapt(base_path, "gelsight", tiny_dataset, tmp_path / "zs",
                        zero_shot_from="gsmini", log=lambda *a: None)
  zs = load_backbone(out)
  for (_, a), (_, b) in zip(_leaves(zs.params["encoders"]["gsmini"]),
                            _leaves(zs.params["encoders"]["gelsight"])):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  np.testing.assert_array_equal(zs.norm_stats["gelsight"][1], zs.norm_stats["gsmini"][1])
  with pytest.raises(ValueError, match="cannot use the encoder of 'xela'"):
    adapt.zero_shot(load_backbone(base_path), zs.model.spec("gelsight"), "xela")


def test_a_backbone_pretrained_with_summary_heads_adapts_without_them():
  import dataclasses

  import jax.numpy as jnp

  from experiments.configs import htt_tiny
  from htt_jax.model.htt import HTT, ModelConfig
  from htt_jax.pretraining.train_step import mae_losses
  from htt_jax.sensors import get
  cfg = htt_tiny.get_config()
  pretrained = HTT.create(dataclasses.replace(ModelConfig.from_config(cfg.model), summary_heads=True),
                          cfg.sensors, cfg.pairs)
  model = adapt.with_sensor(pretrained, get("gelsight"))
  assert not model.config.summary_heads and dataclasses.replace(model.config, summary_heads=True) == pretrained.config
  params = dict(pretrained.init(jax.random.key(0), with_heads=False))
  encoder, decoder = adapt.init_new_sensor(model, "gelsight", jax.random.key(1))
  params["encoders"] = dict(params["encoders"], gelsight=encoder)
  params["decoders"] = {"gelsight": decoder}
  x = jnp.zeros((2,) + model.window_shape("gelsight"), jnp.float32)
  assert np.isfinite(float(mae_losses(model, params, {"gelsight": x}, jax.random.key(2))["gelsight"]))
