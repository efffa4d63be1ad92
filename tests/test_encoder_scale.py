"""benchmarks.encoder_scale: the rescaled encoder and the spread statistic it reports (E31)."""

import dataclasses

import jax
import numpy as np

from benchmarks import encoder_scale
from experiments.configs import htt_tiny
from htt_jax.model import positions, tokenizers
from htt_jax.model.htt import HTT, ModelConfig, all_ids


def _model(**changes):
  cfg = htt_tiny.get_config()
  config = dataclasses.replace(ModelConfig.from_config(cfg.model), **changes)
  return HTT.create(config, cfg.sensors, cfg.pairs)


def _tokens(model, params, sensor, x):
  patches = tokenizers.patchify(model.spec(sensor), x)
  return np.asarray(model.encode_tokens(params, sensor, patches, all_ids(*patches.shape[:2])))


def test_scaling_multiplies_the_patch_projection_s_part_of_the_tokens_and_nothing_else():
  model = _model(taxel_encoder_depth=0)  # tokens = projection + positions, exactly
  params = model.init(jax.random.key(0))
  spec = model.spec("xela")
  x = np.random.default_rng(0).normal(size=(4, spec.frames_per_window, spec.channels)).astype(np.float32)
  pos = positions.for_sensor(spec, None, model.config.dim)
  scaled = encoder_scale.scaled_encoder(params, "xela", 0.25)
  np.testing.assert_allclose(_tokens(model, scaled, "xela", x) - pos,
                             0.25 * (_tokens(model, params, "xela", x) - pos), rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(_tokens(model, scaled, "tac02", np.zeros((1, 40, 75), np.float32)),
                                _tokens(model, params, "tac02", np.zeros((1, 40, 75), np.float32)))


def test_scaling_touches_only_the_output_projections_of_the_blocks():
  model = _model()
  params = model.init(jax.random.key(0))
  scaled = encoder_scale.scaled_encoder(params, "xela", 0.5)
  flat = dict(jax.tree_util.tree_leaves_with_path(params))
  named = ("'patch_embed'", "'attn']['out'", "'mlp']['fc2'")
  changed = 0
  for path, leaf in jax.tree_util.tree_leaves_with_path(scaled):
    key = jax.tree_util.keystr(path)
    if key.startswith("['encoders']['xela']") and any(n in key for n in named):
      np.testing.assert_allclose(leaf, 0.5 * flat[path], rtol=1e-6)
      changed += 1
    else:
      np.testing.assert_array_equal(leaf, flat[path])
  assert changed == 2 + 4 * model.config.taxel_encoder_depth  # kernel and bias of each
  np.testing.assert_array_equal(params["encoders"]["xela"]["patch_embed"]["kernel"],
                                model.init(jax.random.key(0))["encoders"]["xela"]["patch_embed"]["kernel"])


def test_participation_ratio_counts_the_directions_the_variance_spreads_over():
  rng = np.random.default_rng(0)
  iso = rng.normal(size=(20000, 6)) @ np.linalg.qr(rng.normal(size=(6, 6)))[0]
  assert abs(encoder_scale.participation_ratio(np.c_[iso, np.zeros((20000, 4))]) - 6) < 0.1
  assert abs(encoder_scale.participation_ratio(np.outer(rng.normal(size=5000), rng.normal(size=8))) - 1) < 1e-6
