"""Tokenizers round-trip exactly; masking has static sizes and varies across samples and steps."""

import jax
import numpy as np
import pytest

from htt_jax import sensors
from htt_jax.model import tokenizers


@pytest.mark.parametrize("name", ["gsmini", "dtact9", "xela", "tac02", "gelsight"])
def test_patchify_roundtrip_is_exact(name):
  spec = sensors.get(name)
  shape = (spec.frames_per_window, 48, 64, 3) if spec.is_optical else (spec.frames_per_window, spec.channels)
  x = np.random.default_rng(0).normal(size=(3,) + shape).astype(np.float32)
  patches = tokenizers.patchify(spec, x)
  n_time = spec.frames_per_window // spec.patch_time
  expected_n = n_time * (48 // 16) * (64 // 16) if spec.is_optical else n_time
  assert patches.shape == (3, expected_n, spec.patch_dim() if spec.is_optical else spec.patch_time * spec.channels)
  np.testing.assert_array_equal(np.asarray(tokenizers.unpatchify(spec, patches, shape)), x)


def test_optical_patch_holds_one_tubelet():
  spec = sensors.get("gsmini")
  x = np.zeros((1, 4, 32, 32, 3), np.float32)
  x[0, 2:4, 16:32, 0:16, :] = 1.0  # second tubelet, bottom-left patch
  patches = np.asarray(tokenizers.patchify(spec, x))
  lit = np.flatnonzero(patches[0].sum(-1))
  assert lit.tolist() == [1 * 4 + 2 * 1 + 0]  # (t=1, row=1, col=0) in (t, row, col) order
  assert patches[0, lit[0]].min() == 1.0


def test_paper_token_counts():
  assert sensors.get("gsmini").num_tokens(224) == 392
  assert sensors.get("dtact9").num_tokens(224) == 392
  assert sensors.get("xela").num_tokens() == 5
  assert sensors.get("tac02").num_tokens() == 10
  assert [sensors.get(s).frames_per_window for s in ("gsmini", "xela", "tac02")] == [4, 20, 40]


@pytest.mark.parametrize("n,ratio", [(392, 0.75), (392, 0.9), (5, 0.6), (5, 0.8), (10, 0.6), (10, 0.8), (32, 0.9)])
def test_masking_sizes_and_partition(n, ratio):
  keep, mask = tokenizers.random_masking(jax.random.key(0), 8, n, ratio)
  keep, mask = np.asarray(keep), np.asarray(mask)
  assert mask.shape == (8, int(round(ratio * n)))
  assert keep.shape == (8, n - int(round(ratio * n)))
  for k, m in zip(keep, mask):
    assert sorted(np.concatenate([k, m]).tolist()) == list(range(n))


def test_masking_differs_across_samples_and_steps():
  keep_a, _ = tokenizers.random_masking(jax.random.key(0), 16, 392, 0.75)
  keep_b, _ = tokenizers.random_masking(jax.random.fold_in(jax.random.key(0), 1), 16, 392, 0.75)
  sets_a = {frozenset(np.asarray(k).tolist()) for k in keep_a}
  assert len(sets_a) == 16  # every sample has its own mask
  assert not np.array_equal(np.sort(keep_a, 1), np.sort(keep_b, 1))  # and every step


@pytest.mark.parametrize("name,taxels", [("xela", 16), ("tac02", 25)])
def test_drop_taxels_blanks_whole_taxels_at_every_time(name, taxels):
  spec = sensors.get(name)
  x = np.random.default_rng(1).normal(size=(6, 3, spec.patch_time * spec.channels)).astype(np.float32)
  out = np.asarray(tokenizers.drop_taxels(jax.random.key(2), spec, x, 0.5))
  x4, out4 = (a.reshape(6, 3, spec.patch_time, taxels, 3) for a in (x, out))
  blank = np.all(out4 == 0, axis=(1, 2, 4))  # [B, taxels]: every axis, time and token of a taxel
  assert np.all(blank.sum(1) == round(0.5 * taxels))
  kept = ~blank
  np.testing.assert_array_equal(out4.transpose(0, 3, 1, 2, 4)[kept], x4.transpose(0, 3, 1, 2, 4)[kept])
  assert len({tuple(b) for b in blank}) > 1  # the blanked taxels differ between samples


@pytest.mark.parametrize("name,time_tokens", [("xela", 1), ("xela", 2), ("tac02", 1)])
def test_taxel_tokens_hold_one_taxel_each_and_sit_on_its_grid(name, time_tokens):
  import dataclasses

  from htt_jax.model import positions
  base = sensors.get(name)
  pt = base.frames_per_window // time_tokens
  spec = dataclasses.replace(base, taxel_tokens="taxel", patch_time=pt)
  taxels = base.channels // 3
  x = np.random.default_rng(0).normal(size=(2, base.frames_per_window, base.channels)).astype(np.float32)
  patches = np.asarray(tokenizers.patchify(spec, x))
  assert patches.shape == (2, time_tokens * taxels, pt * 3) == (2, spec.num_tokens(), spec.patch_dim())
  for t, k in [(0, 0), (time_tokens - 1, taxels - 1), (0, 5)]:  # token t * taxels + k: taxel k's x, y, z
    np.testing.assert_array_equal(patches[:, t * taxels + k].reshape(2, pt, 3),
                                  x[:, t * pt:(t + 1) * pt, 3 * k:3 * k + 3])
  np.testing.assert_array_equal(np.asarray(tokenizers.unpatchify(spec, patches, x.shape[1:])), x)
  assert tokenizers.token_grid(spec, None) == (time_tokens,) + base.taxel_grid
  emb = positions.for_sensor(spec, None, 192)
  assert emb.shape == (spec.num_tokens(), 192) and len(np.unique(emb.round(5), axis=0)) == spec.num_tokens()
  with pytest.raises(ValueError, match="drop_taxels"):
    tokenizers.drop_taxels(jax.random.key(0), spec, patches, 0.5)


def test_optical_patch_size_sets_every_optical_sensor_s_patches_only():
  from htt_jax.model.htt import HTT, ModelConfig, embed
  model = HTT.create(ModelConfig(image_size=64, optical_patch_size=8), ["xela", "gsmini", "dtact9"])
  for name in ("gsmini", "dtact9"):
    assert model.spec(name).patch_size == 8 and model.num_tokens(name) == 2 * (64 // 8) ** 2
  assert model.spec("xela") == sensors.get("xela")
  assert model.config.tokenized(model.spec("gsmini")) == model.spec("gsmini")  # idempotent
  assert HTT.create(ModelConfig(image_size=64), ["gsmini"]).spec("gsmini") == sensors.get("gsmini")
  x = np.random.default_rng(0).normal(size=(2, 4, 64, 64, 3)).astype(np.float32)
  patches = tokenizers.patchify(model.spec("gsmini"), x)
  assert patches.shape == (2, 128, 2 * 8 * 8 * 3)
  np.testing.assert_array_equal(np.asarray(tokenizers.unpatchify(model.spec("gsmini"), patches, x.shape[1:])), x)
  params = model.init(jax.random.key(0))
  assert embed(model, params, "gsmini", x).shape == (2, 128, model.config.dim)
  with pytest.raises(ValueError, match="image_size 60 must be a multiple of 8"):
    HTT.create(ModelConfig(image_size=60, optical_patch_size=8), ["gsmini"])
  with pytest.raises(ValueError, match="model.optical_patch_size must be an integer >= 0"):
    ModelConfig(optical_patch_size=-4)


def test_model_config_tokenizes_taxel_sensors_by_taxel_only_when_asked():
  from htt_jax.model.htt import HTT, ModelConfig
  paper = HTT.create(ModelConfig(image_size=64), ["xela", "gsmini"])
  assert paper.spec("xela") == sensors.get("xela") and paper.num_tokens("xela") == 5
  model = HTT.create(ModelConfig(image_size=64, taxel_tokens="taxel", taxel_time_tokens=2), ["xela", "gsmini"])
  xela = model.spec("xela")
  assert (xela.taxel_tokens, xela.patch_time, model.num_tokens("xela")) == ("taxel", 10, 32)
  assert model.spec("gsmini") == sensors.get("gsmini")
  assert model.config.tokenized(xela) == xela  # idempotent: a stored (already tokenized) spec is kept
  assert sensors.spec_from_dict(__import__("dataclasses").asdict(xela)) == xela  # backbone.json round trip
  with pytest.raises(ValueError, match="'xela': 20 frames per window do not split into model.taxel_time_tokens=3"):
    HTT.create(ModelConfig(image_size=64, taxel_tokens="taxel", taxel_time_tokens=3), ["xela"])
  with pytest.raises(ValueError, match="model.taxel_tokens must be 'time' or 'taxel'"):
    ModelConfig(taxel_tokens="row")
  with pytest.raises(ValueError, match="taxel_grid"):
    sensors.SensorSpec(name="t", family="taxel", rate_hz=100.0, frame_shape=(48,), patch_time=4, taxel_grid=(3, 3))
