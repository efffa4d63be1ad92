"""The pretraining step's gradient semantics (DESIGN §4), on the tiny config."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import htt_tiny
from htt_jax.model import summaries, tokenizers
from htt_jax.model.htt import HTT, ModelConfig, all_ids
from htt_jax.pretraining import losses, optimizer
from htt_jax.pretraining import train_step as ts
from htt_jax.pretraining.synthetic_batch import synthetic_batch


@pytest.fixture(scope="module")
def setup():
  cfg = htt_tiny.get_config()
  model = HTT.create(ModelConfig.from_config(cfg.model), cfg.sensors, cfg.pairs)
  params = model.init(jax.random.key(0))
  x = ts.flatten_batch(model, jax.tree.map(jnp.asarray, synthetic_batch(model, 4)))
  return cfg, model, params, x


def _mean(d):
  return sum(d.values()) / len(d)


def _leaves(tree):
  return [np.asarray(l) for l in jax.tree.leaves(tree)]


def _assert_every_leaf_nonzero(tree, where):
  for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
    assert np.any(np.asarray(leaf) != 0), f"{where}{jax.tree_util.keystr(path)} got a zero gradient"


@pytest.mark.parametrize("literal", [False, True])
def test_alignment_gradient_is_exactly_zero_on_encoders(setup, literal):
  _, model, params, x = setup
  g = jax.jit(jax.grad(lambda p: _mean(ts.align_losses(model, p, x, jax.random.key(1),
                                                       target_from_full_pass=literal))))(params)
  for leaf in _leaves(g["encoders"]):
    assert np.all(leaf == 0)
  _assert_every_leaf_nonzero(g["trunk"], "trunk")
  for name in g["predictors"]:
    _assert_every_leaf_nonzero(g["predictors"][name], f"predictors/{name}")
  for leaf in _leaves(g["decoders"]):
    assert np.all(leaf == 0)


def test_no_gradient_flows_through_regression_targets(setup):
  _, model, params, x = setup
  rng = jax.random.key(2)
  h_fixed = jax.tree.map(np.asarray, ts.full_pass(model, params, x))

  def loss_with_constant_targets(p):
    preds = ts.align_predictions(model, p, x, ts.full_pass(model, p, x), rng)
    return _mean({n: losses.align_loss(pred, tokenizers.gather_tokens(h_fixed[n.split("->")[1]], mask))
                  for n, (pred, _, mask) in preds.items()})

  g_step = jax.jit(jax.grad(lambda p: _mean(ts.align_losses(model, p, x, rng))))(params)
  g_const = jax.jit(jax.grad(loss_with_constant_targets))(params)
  for a, b in zip(_leaves(g_step), _leaves(g_const)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8)


def test_mae_gradient_reaches_every_encoder_decoder_and_trunk(setup):
  _, model, params, x = setup
  g = jax.jit(jax.grad(lambda p: _mean(ts.mae_losses(model, p, x, jax.random.key(3)))))(params)
  for group in ("encoders", "decoders"):
    assert set(g[group]) == {"xela", "dtact9", "tac02", "gsmini"}
    for sensor in g[group]:
      _assert_every_leaf_nonzero(g[group][sensor], f"{group}/{sensor}")
  _assert_every_leaf_nonzero(g["trunk"], "trunk")
  for leaf in _leaves(g["predictors"]):
    assert np.all(leaf == 0)


def test_mae_target_switch_keeps_or_removes_each_patchs_level():
  rng = np.random.default_rng(0)
  patches = jnp.asarray(rng.normal(size=(2, 3, 8)) * 3.0 + 5.0, jnp.float32)
  # A prediction equal to the patches is perfect only for the raw target, and one equal to the
  # norm-pix target only for norm-pix: the switch changes what is reconstructed.
  assert float(losses.mae_loss(patches, patches, norm_pix_target=False)) == 0.0
  assert float(losses.mae_loss(patches, patches, norm_pix_target=True)) > 1.0
  normed = losses.norm_pix(patches)
  assert float(losses.mae_loss(normed, patches, norm_pix_target=True)) == 0.0
  # Scaling a patch (a harder press) leaves the norm-pix target unchanged, not the raw one.
  np.testing.assert_allclose(losses.norm_pix(2 * patches), normed, atol=1e-5)


def test_mae_losses_apply_the_target_per_family(setup):
  _, model, params, x = setup
  rng = jax.random.key(3)
  both = ts.mae_losses(model, params, x, rng)
  optical_only = ts.mae_losses(model, params, x, rng, ts.MaeSettings(norm_pix_families=("optical",)))
  for sensor in both:
    same = np.isclose(float(both[sensor]), float(optical_only[sensor]), rtol=1e-6)
    assert same == model.spec(sensor).is_optical, sensor


def test_tube_masking_masks_the_same_positions_at_every_time(setup):
  _, model, _, _ = setup
  tube = ts.MaeSettings(tube_masking=True)
  for sensor in ("gsmini", "xela"):
    spec, n = model.spec(sensor), model.num_tokens(sensor)
    keep, mask = (np.asarray(a) for a in ts.mae_masks(model, sensor, jax.random.key(5), 4, tube))
    assert keep.shape[1] + mask.shape[1] == n
    for b in range(4):
      assert sorted(np.concatenate([keep[b], mask[b]])) == list(range(n))
    if spec.is_optical:  # positions (id mod S) masked at one time are masked at all of them
      t = tokenizers.token_grid(spec, model.config.image_size)[0]
      s = n // t
      for b in range(4):
        assert sorted(mask[b]) == sorted(p + k * s for p in set(mask[b] % s) for k in range(t))
    else:  # taxel tokens are time patches: tube masking leaves them as random masking does
      ref = [np.asarray(a) for a in ts.mae_masks(model, sensor, jax.random.key(5), 4)]
      np.testing.assert_array_equal(mask, ref[1])


def test_taxel_drop_changes_the_taxel_mae_only(setup):
  _, model, params, x = setup
  rng = jax.random.key(3)
  plain = ts.mae_losses(model, params, x, rng)
  dropped = ts.mae_losses(model, params, x, rng, ts.MaeSettings(taxel_drop=0.5))
  for sensor in plain:
    same = np.isclose(float(plain[sensor]), float(dropped[sensor]), rtol=1e-6)
    assert same == model.spec(sensor).is_optical, sensor


def _with(model, **changes):
  """The model with `changes` to its ModelConfig (same sensors and pairs)."""
  import dataclasses
  return HTT(dataclasses.replace(model.config, **changes), model.specs, model.pairs)


def _mae_pass(model, params, x, rng, sensor):
  """`mae_losses`' pass for one sensor, by hand: (patches, keep, mask, trunk tokens of the visible)."""
  keep, mask = ts.mae_masks(model, sensor, ts._sensor_rng(rng, model, sensor), x[sensor].shape[0])
  patches = tokenizers.patchify(model.spec(sensor), x[sensor])
  z = model.trunk(params, model.encode_tokens(params, sensor, tokenizers.gather_tokens(patches, keep), keep))
  return patches, keep, mask, z


def test_spectral_weight_adds_the_spectral_loss_to_the_optical_mae_only(setup):
  _, model, params, x = setup
  rng = jax.random.key(3)
  plain = ts.mae_losses(model, params, x, rng)
  spectral = ts.mae_losses(model, params, x, rng, ts.MaeSettings(spectral_weight=0.5))
  for sensor in plain:
    spec = model.spec(sensor)
    if not spec.is_optical:
      assert float(spectral[sensor]) == float(plain[sensor]), sensor
      continue
    # The same masks and prediction: the difference is the weighted spectral term.
    patches, keep, mask, z = _mae_pass(model, params, x, rng, sensor)
    pred = model.decode(params, sensor, z, keep, mask)
    term = losses.spectral_loss(pred, tokenizers.gather_tokens(patches, mask), spec.patch_time, spec.patch_size)
    assert float(term) > 0, sensor
    np.testing.assert_allclose(float(spectral[sensor]), float(plain[sensor]) + 0.5 * float(term), rtol=1e-4)


def test_encoder_l2_adds_the_encoder_output_mean_square_to_the_named_families_only(setup):
  cfg, model, params, x = setup
  rng = jax.random.key(3)
  plain = ts.mae_losses(model, params, x, rng)
  changed = cfg.copy_and_resolve_references()
  changed.mae_encoder_l2_weight = 0.01
  settings = ts.MaeSettings.from_config(changed)  # the config keys reach the step
  assert settings.encoder_l2_weight == 0.01 and settings.encoder_l2_families == ("taxel",)
  penalised = ts.mae_losses(model, params, x, rng, settings)
  for sensor in plain:
    spec = model.spec(sensor)
    if spec.is_optical:
      assert float(penalised[sensor]) == float(plain[sensor]), sensor
      continue
    # The same masks: the difference is the weighted mean square of the encoder's visible tokens.
    keep, _ = ts.mae_masks(model, sensor, ts._sensor_rng(rng, model, sensor), x[sensor].shape[0])
    seen = tokenizers.gather_tokens(tokenizers.patchify(spec, x[sensor]), keep)
    tokens = model.encode_tokens(params, sensor, seen, keep)
    term = float(jnp.mean(tokens * tokens))
    assert term > 0.1, sensor
    np.testing.assert_allclose(float(penalised[sensor]), float(plain[sensor]) + 0.01 * term, rtol=1e-5)
  optical = ts.mae_losses(model, params, x, rng, ts.MaeSettings(encoder_l2_weight=0.01,
                                                                encoder_l2_families=("optical",)))
  for sensor in plain:  # the families switch which sensors pay it
    assert (float(optical[sensor]) > float(plain[sensor])) == model.spec(sensor).is_optical, sensor


def test_spectral_loss_is_blind_to_where_a_texture_sits_but_not_to_its_scale():
  rng = np.random.default_rng(0)
  pt, p = 2, 16
  frames = rng.normal(size=(1, 3, pt, p, p, 3)).astype(np.float32)
  target = jnp.asarray(frames.reshape(1, 3, -1))
  shifted = jnp.asarray(np.roll(frames, (5, 3), axis=(3, 4)).reshape(1, 3, -1))  # circular shift
  assert float(losses.spectral_loss(shifted, target, pt, p)) < 1e-8
  assert float(losses.mae_loss(shifted, target, norm_pix_target=False)) > 1.0
  smoother = jnp.asarray((frames + np.roll(frames, 1, axis=3)).reshape(1, 3, -1) / 2)  # low-passed
  assert float(losses.spectral_loss(smoother, target, pt, p)) > 0.05
  g = jax.grad(lambda q: losses.spectral_loss(q, target, pt, p))(jnp.zeros_like(target))
  assert bool(jnp.isfinite(g).all())


def test_summary_heads_add_the_window_level_loss_and_leave_the_rest_as_it_was(setup):
  _, model, params, x = setup
  with_heads = _with(model, summary_heads=True)
  p = with_heads.init(jax.random.key(0))
  for group in params:  # the same draw for every other group
    assert all(np.array_equal(a, b) for a, b in zip(_leaves(params[group]), _leaves(p[group]))), group
  rng = jax.random.key(3)
  plain = ts.mae_losses(model, params, x, rng)
  summed = ts.mae_losses(with_heads, p, x, rng)
  for sensor in plain:
    spec = model.spec(sensor)
    patches, _, _, z = _mae_pass(model, params, x, rng, sensor)
    w, b = p["summaries"][sensor]["kernel"], p["summaries"][sensor]["bias"]
    level = x[sensor].mean(axis=1) if not spec.is_optical else patches.mean(axis=-1)  # taxel: per channel
    term = float(jnp.mean((z.mean(axis=1) @ w + b - level) ** 2))
    np.testing.assert_allclose(float(summed[sensor]), float(plain[sensor]) + term, rtol=1e-4)
  g = jax.grad(lambda q: _mean(ts.mae_losses(with_heads, q, x, rng)))(p)
  _assert_every_leaf_nonzero(g["summaries"], "summaries")


def test_summary_texture_forgets_where_the_texture_and_the_load_are():
  from htt_jax import sensors
  rng = np.random.default_rng(0)
  optical, taxel = sensors.get("gsmini"), sensors.get("xela")
  pt, p = optical.patch_time, optical.patch_size
  patches = jnp.asarray(rng.normal(size=(2, 6, pt * p * p * 3)).astype(np.float32))
  spectrum, = summaries.texture(patches, optical)
  assert spectrum.shape == (2, pt * p * (p // 2 + 1) * 3)
  moved = np.asarray(patches)[:, rng.permutation(6)].reshape(2, 6, pt, p, p, 3)
  moved = np.roll(moved, (3, 5), axis=(3, 4)).reshape(2, 6, -1)  # tokens permuted, rows and columns shifted
  np.testing.assert_allclose(summaries.texture(jnp.asarray(moved), optical)[0], spectrum, rtol=1e-4, atol=1e-4)
  assert not np.allclose(summaries.texture(2 * patches, optical)[0], spectrum, atol=1e-2)
  series = rng.normal(size=(2, 20, taxel.channels)).astype(np.float32)
  perm = np.concatenate([3 * t + np.arange(3) for t in rng.permutation(taxel.channels // 3)])
  sorted_levels, std = summaries.texture(tokenizers.patchify(taxel, jnp.asarray(series)), taxel)
  swapped = summaries.texture(tokenizers.patchify(taxel, jnp.asarray(series[..., perm])), taxel)
  np.testing.assert_allclose(swapped[0], sorted_levels, rtol=1e-5, atol=1e-6)  # which taxel: forgotten
  np.testing.assert_allclose(std, series.std(axis=1), rtol=1e-4, atol=1e-5)
  levels = series.mean(axis=1).reshape(2, -1, 3)
  np.testing.assert_allclose(sorted_levels.reshape(2, -1, 3), np.sort(levels, axis=1), rtol=1e-5, atol=1e-6)


def test_a_windows_levels_and_texture_do_not_depend_on_how_its_taxels_are_tokenized():
  import dataclasses

  from htt_jax import sensors
  for name in ("xela", "tac02"):
    time_spec = sensors.get(name)
    taxel_spec = dataclasses.replace(time_spec, taxel_tokens="taxel", patch_time=time_spec.frames_per_window)
    series = jnp.asarray(np.random.default_rng(1).normal(size=(3, time_spec.frames_per_window, time_spec.channels)),
                         jnp.float32)
    by_time, by_taxel = (tokenizers.patchify(s, series) for s in (time_spec, taxel_spec))
    np.testing.assert_allclose(summaries.levels(by_taxel, taxel_spec), summaries.levels(by_time, time_spec),
                               rtol=1e-5, atol=1e-6)
    for a, b in zip(summaries.texture(by_taxel, taxel_spec), summaries.texture(by_time, time_spec)):
      np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    seen = summaries.texture(by_taxel[:, :4], taxel_spec)[0]  # 4 taxels seen: their loads, sorted
    first_four = np.asarray(series)[..., :12].mean(1).reshape(3, 4, 3)
    np.testing.assert_allclose(seen.reshape(3, 4, 3), np.sort(first_four, axis=1), rtol=1e-5, atol=1e-6)


def test_load_shape_forgets_which_taxel_and_how_hard_but_not_how_the_load_spreads():
  from htt_jax import sensors
  spec = sensors.get("xela")
  rng = np.random.default_rng(2)
  series = rng.normal(size=(2, 20, spec.channels)).astype(np.float32) * 0.1
  series[..., 2::3] += np.linspace(0, 30, spec.channels // 3)  # a spread of normal loads, std >> the floor
  shape = np.asarray(summaries.load_shape(tokenizers.patchify(spec, jnp.asarray(series)), spec))
  assert shape.shape == (2, spec.channels // 3) and np.all(np.diff(shape, axis=1) >= 0)
  np.testing.assert_allclose(shape.mean(1), 0, atol=1e-5)
  perm = np.concatenate([3 * t + np.arange(3) for t in rng.permutation(spec.channels // 3)])
  pressed = series[..., perm].copy()
  pressed[..., 2::3] = 3 * pressed[..., 2::3] + 5  # the same spread under a harder grasp, on other taxels
  again = np.asarray(summaries.load_shape(tokenizers.patchify(spec, jnp.asarray(pressed)), spec))
  np.testing.assert_allclose(again, shape, rtol=0, atol=0.02)  # the floor: 1 % of the scale
  peaked = series.copy()
  peaked[..., 2::3] = 0.0
  peaked[..., 2] = 30.0  # all of the load on one taxel: another shape
  peaked_shape = np.asarray(summaries.load_shape(tokenizers.patchify(spec, jnp.asarray(peaked)), spec))
  assert np.abs(peaked_shape - shape).max() > 1
  with pytest.raises(ValueError, match="'gsmini': the load shape is of"):
    summaries.load_shape(jnp.zeros((1, 2, 3)), sensors.get("gsmini"))


def test_standardised_summary_loss_is_each_values_unexplained_variance_and_blind_to_its_scale():
  rng = np.random.default_rng(0)
  part = rng.normal(size=(32, 6)).astype(np.float32) * np.array([1, 1, 1, 1, 100, 0.01], np.float32)
  pred = part + rng.normal(size=part.shape).astype(np.float32) * part.std(0)
  var = part.var(0)
  expected = np.mean((pred - part) ** 2 / (var + 0.01 * var.mean() + 1e-8))
  got = losses.summary_loss(jnp.asarray(pred), [jnp.asarray(part)], standardise=True)
  np.testing.assert_allclose(float(got), expected, rtol=1e-5)
  scale = np.float32(7.0)  # the part's unit changed: the same loss
  rescaled = losses.summary_loss(jnp.asarray(pred * scale), [jnp.asarray(part * scale)], standardise=True)
  np.testing.assert_allclose(float(rescaled), float(got), rtol=1e-3)
  plain = losses.summary_loss(jnp.asarray(pred), [jnp.asarray(part)])
  np.testing.assert_allclose(float(plain), np.mean((pred - part) ** 2), rtol=1e-5)
  g = jax.grad(lambda q: losses.summary_loss(q, [jnp.asarray(part)], standardise=True))(jnp.asarray(pred))
  np.testing.assert_allclose(np.asarray(g), 2 * (pred - part) / (var + 0.01 * var.mean() + 1e-8) / part.size,
                             rtol=1e-4, atol=1e-7)


def test_image_power_forgets_where_the_contact_is_and_reads_only_the_visible_tokens():
  from htt_jax import sensors
  rng = np.random.default_rng(0)
  spec = sensors.get("gsmini")
  size = 32  # 2 x 2 patches per frame
  video = rng.normal(size=(2, spec.frames_per_window, 32, 32, 3)).astype(np.float32)
  patches = tokenizers.patchify(spec, jnp.asarray(video))
  power = summaries.image_power(patches, spec, size)
  assert power.shape == (2, 16) and np.all(np.isfinite(power))
  moved = tokenizers.patchify(spec, jnp.asarray(np.roll(video, (3, 5), axis=(2, 3))))
  np.testing.assert_allclose(summaries.image_power(moved, spec, size), power, rtol=1e-4, atol=1e-5)
  assert not np.allclose(summaries.image_power(2 * patches, spec, size), power, atol=1e-2)
  visible = tokenizers.id_mask(jnp.asarray([[0, 2], [1, 3]]), patches.shape[1])
  np.testing.assert_array_equal(visible.sum(axis=1), [2, 2])
  some = summaries.image_power(patches, spec, size, visible)
  hidden = np.asarray(patches).copy()
  hidden[np.asarray(visible) == 0] *= 5.0  # what the encoder did not see
  np.testing.assert_allclose(summaries.image_power(jnp.asarray(hidden), spec, size, visible), some, rtol=1e-5)
  assert not np.allclose(some, power, atol=1e-2)


@pytest.mark.parametrize("texture,image_power,standardise,weight,taxel_tokens,load_shape", [
    ("window", False, False, 1.0, "time", False), ("visible", False, False, 1.0, "time", False),
    ("visible", True, False, 1.0, "time", False), ("visible", False, True, 0.3, "time", False),
    ("window", False, False, 1.0, "taxel", False), ("visible", False, False, 1.0, "taxel", False),
    ("visible", False, False, 1.0, "time", True), ("visible", False, False, 1.0, "taxel", True)])
def test_summary_texture_adds_one_mse_per_texture_part_of_the_patches_it_names(setup, texture, image_power,
                                                                               standardise, weight, taxel_tokens,
                                                                               load_shape):
  _, model, params, x = setup
  if taxel_tokens != "time":
    model = _with(model, taxel_tokens=taxel_tokens)
    params = model.init(jax.random.key(0))
  textured = _with(model, summary_heads=True, summary_texture=texture, summary_image_power=image_power,
                   summary_load_shape=load_shape)
  levels_only = _with(textured, summary_texture="none")
  p = textured.init(jax.random.key(0))
  rng = jax.random.key(3)
  plain = ts.mae_losses(model, params, x, rng)
  summed = ts.mae_losses(textured, p, x, rng, ts.MaeSettings(summary_standardise=standardise,
                                                              summary_weight=weight))
  for sensor in plain:
    spec = model.spec(sensor)
    patches, keep, _, z = _mae_pass(model, params, x, rng, sensor)
    pred = z.mean(axis=1) @ p["summaries"][sensor]["kernel"] + p["summaries"][sensor]["bias"]
    source = patches if texture == "window" else tokenizers.gather_tokens(patches, keep)
    parts = [summaries.levels(patches, spec)] + summaries.texture(source, spec)
    if image_power and spec.is_optical:
      visible = None if texture == "window" else tokenizers.id_mask(keep, patches.shape[1])
      parts.append(summaries.image_power(patches, spec, model.config.image_size, visible))
    if load_shape and not spec.is_optical:
      parts.append(summaries.load_shape(source, spec))
    assert sum(q.shape[1] for q in parts) == textured.summary_dim(sensor) == pred.shape[1]
    assert levels_only.summary_dim(sensor) == parts[0].shape[1]
    term, start = 0.0, 0
    for part in parts:
      var = part.var(axis=0) + 0.01 * part.var(axis=0).mean() + 1e-8 if standardise else 1.0
      term += float(jnp.mean((pred[:, start:start + part.shape[1]] - part) ** 2 / var))
      start += part.shape[1]
    np.testing.assert_allclose(float(summed[sensor]), float(plain[sensor]) + weight * term, rtol=1e-4)


def test_visible_target_tokens_ignore_masked_values(setup):
  _, model, params, x = setup
  rng = jax.random.key(4)
  for literal in (False, True):
    preds = ts.align_predictions(model, params, x, ts.full_pass(model, params, x), rng,
                                 target_from_full_pass=literal)
    for name, (pred, _, mask) in preds.items():
      src, tgt = name.split("->")
      spec = model.spec(tgt)
      patches = np.array(tokenizers.patchify(spec, x[tgt]))
      for b in range(patches.shape[0]):
        patches[b, np.asarray(mask[b])] += 3.0  # perturb only the masked target patches
      x2 = dict(x, **{tgt: tokenizers.unpatchify(spec, jnp.asarray(patches), x[tgt].shape[1:])})
      pred2 = ts.align_predictions(model, params, x2, ts.full_pass(model, params, x2), rng,
                                   target_from_full_pass=literal)[name][0]
      if literal:  # the literal reading leaks masked tokens through the full pass
        assert not np.allclose(pred, pred2, atol=1e-4), name
      else:
        np.testing.assert_allclose(pred, pred2, rtol=1e-6, atol=1e-6, err_msg=name)


def test_alpha_zero_leaves_predictors_untouched(setup):
  cfg, model, params, x = setup
  cfg = cfg.copy_and_resolve_references()
  cfg.align_weight_max = 0.0  # the "MAE (ours)" baseline switch
  tx = optimizer.make_optimizer(cfg.optim, cfg.total_steps)
  state = ts.TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params))
  step = jax.jit(ts.make_train_step(model, tx, cfg))
  batch = synthetic_batch(model, 4, seed=1)
  for _ in range(3):
    state, metrics = step(state, batch, jax.random.key(5))
  assert float(metrics["alpha"]) == 0.0
  for a, b in zip(_leaves(params["predictors"]), _leaves(state.params["predictors"])):
    np.testing.assert_array_equal(a, b)
  for group in ("encoders", "trunk", "decoders"):
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(params[group]), _leaves(state.params[group]))), group


@pytest.fixture(scope="module")
def tiny_step(setup):
  cfg, model, _, _ = setup
  tx = optimizer.make_optimizer(cfg.optim, cfg.total_steps)
  return tx, jax.jit(ts.make_train_step(model, tx, cfg))


def test_predictors_train_once_alpha_is_positive(setup, tiny_step):
  cfg, model, params, _ = setup
  tx, step = tiny_step
  state = ts.TrainState(step=jnp.ones((), jnp.int32), params=params, opt_state=tx.init(params))
  state, metrics = step(state, synthetic_batch(model, 4), jax.random.key(6))
  assert float(metrics["alpha"]) > 0
  for name in params["predictors"]:
    assert any(not np.array_equal(a, b) for a, b in
               zip(_leaves(params["predictors"][name]), _leaves(state.params["predictors"][name]))), name


def test_mae_loss_halves_in_200_steps_on_a_fixed_batch(setup, tiny_step):
  cfg, model, params, _ = setup
  tx, step = tiny_step
  state = ts.TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params))
  batch = jax.tree.map(jnp.asarray, synthetic_batch(model, 4, seed=7))
  maes = []
  for _ in range(200):
    state, metrics = step(state, batch, jax.random.key(8))
    assert all(np.isfinite(float(v)) for v in metrics.values())
    maes.append(float(metrics["mae"]))
  assert np.mean(maes[-10:]) <= 0.5 * np.mean(maes[:5]), (maes[:5], maes[-10:])


def test_mae_mask_ratio_switch_sets_how_many_tokens_a_family_masks():
  from experiments.training.model_summary import build_model
  cfg = htt_tiny.get_config()
  default = build_model(cfg)
  cfg.mae_mask_ratio.optical = 0.5
  model = build_model(cfg)
  for sensor in ("gsmini", "xela"):
    n = model.num_tokens(sensor)
    keep, mask = (np.asarray(a) for a in ts.mae_masks(model, sensor, jax.random.key(5), 4))
    _, mask_default = (np.asarray(a) for a in ts.mae_masks(default, sensor, jax.random.key(5), 4))
    if model.spec(sensor).is_optical:
      assert mask.shape[1] == round(0.5 * n) != mask_default.shape[1]
    else:  # the other family keeps its registry ratio, and so its masks
      np.testing.assert_array_equal(mask, mask_default)
    assert keep.shape[1] + mask.shape[1] == n
  # the step's MAE loss reads the switched masks: it changes for optical sensors only
  params = default.init(jax.random.key(0))
  x = ts.flatten_batch(default, jax.tree.map(jnp.asarray, synthetic_batch(default, 4)))
  a, b = ts.mae_losses(default, params, x, jax.random.key(3)), ts.mae_losses(model, params, x, jax.random.key(3))
  for sensor in a:
    assert (float(a[sensor]) == float(b[sensor])) != model.spec(sensor).is_optical, sensor


def test_encoder_out_norm_puts_every_sensor_s_tokens_at_one_scale_whatever_the_encoder_weights(setup):
  """`model.encoder_out_norm`: each encoder ends in a layer norm (its own params), so its tokens
  have zero mean and unit variance over the features at init, and scaling the encoder's patch
  and output projections leaves them unchanged; without it the tokens scale with the projection. The step
  still trains every part."""
  from benchmarks.encoder_scale import scaled_encoder
  _, model, _, x = setup
  normed = _with(model, encoder_out_norm=True)
  params = normed.init(jax.random.key(0))
  plain_params = model.init(jax.random.key(0))
  assert "out_norm" not in plain_params["encoders"]["xela"]

  def tokens(m, p, sensor):
    patches = tokenizers.patchify(m.spec(sensor), x[sensor])
    return np.asarray(m.encode_tokens(p, sensor, patches, all_ids(patches.shape[0], patches.shape[1])))

  for sensor in [s.name for s in model.specs]:
    assert set(params["encoders"][sensor]["out_norm"]) == {"scale", "bias"}
    z = tokens(normed, params, sensor)
    np.testing.assert_allclose(z.mean(-1), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.std(-1), 1.0, rtol=1e-3)
    big = tokens(normed, scaled_encoder(params, sensor, 100.0), sensor)
    np.testing.assert_allclose(big.std(-1), 1.0, rtol=1e-3)
    raw = tokens(model, plain_params, sensor)
    raw_big = tokens(model, scaled_encoder(plain_params, sensor, 100.0), sensor)
    assert np.linalg.norm(raw_big) > 3 * np.linalg.norm(raw), sensor
  grads = jax.grad(lambda p: _mean(ts.mae_losses(normed, p, x, jax.random.key(1))))(params)
  for sensor in params["encoders"]:
    _assert_every_leaf_nonzero(grads["encoders"][sensor]["out_norm"], f"encoders/{sensor}/out_norm")
