"""The one jitted pretraining step (DESIGN §4), exactly as the paper's eqs. (1)-(3).

Per paired sample and for each sensor i of the pair:
  1. MAE: z_v = T(E_i(x_v)) on visible tokens; D_i reconstructs the masked patches (norm-pix MSE).
  2. h_i = T(sg(E_i(x))) on all tokens: the source for i -> j and the target for j -> i.
  3. For i -> j: z_v^j = T(sg(E_j(x_v^j))) from the visible target subset only; P_ij(h_i, z_v^j)
     regresses sg(h_j) at the masked target positions.
  L = L_MAE + alpha_t * L_Align.

The trunk is shared, so each pass runs it once per sequence length: sensors whose token sets
have the same length (the two optical sensors) are concatenated along the batch axis
(`trunk_by_length`): the same per-sample computation in fewer, larger matmuls.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from htt_jax.model import tokenizers
from htt_jax.model.htt import HTT, all_ids, predictor_name
from htt_jax.pretraining import losses, schedules


@flax.struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  opt_state: Any


def init_state(model: HTT, tx: optax.GradientTransformation, rng) -> TrainState:
  params = model.init(rng)
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params))


def flatten_batch(model: HTT, batch) -> dict[str, jax.Array]:
  """{pair_name: {sensor: x}} -> {sensor: x}; every model sensor must appear exactly once."""
  flat = {}
  for pair_name, pair_batch in batch.items():
    for sensor, x in pair_batch.items():
      if sensor in flat:
        raise ValueError(f"sensor {sensor!r} appears in more than one pair of the batch")
      flat[sensor] = x
  return flat


def _sensor_rng(rng, model: HTT, sensor: str):
  return jax.random.fold_in(rng, [s.name for s in model.specs].index(sensor))


def trunk_by_length(model: HTT, params, tokens: dict) -> dict:
  """{key: [B_k, L_k, D]} -> {key: T(tokens)}; entries of equal [L, D] and dtype share one
  trunk call on their concatenation along the batch axis (attention and layer norms act per
  sample, so each sample's result is unchanged)."""
  groups: dict = {}
  for key, t in tokens.items():
    groups.setdefault((t.shape[1:], t.dtype), []).append(key)
  out = {}
  for keys in groups.values():
    if len(keys) == 1:
      out[keys[0]] = model.trunk(params, tokens[keys[0]])
      continue
    sizes = np.cumsum([tokens[k].shape[0] for k in keys])[:-1]
    z = model.trunk(params, jnp.concatenate([tokens[k] for k in keys], axis=0))
    out.update(zip(keys, jnp.split(z, sizes, axis=0)))
  return {key: out[key] for key in tokens}


@dataclasses.dataclass(frozen=True)
class MaeSettings:
  """How the MAE objective masks and what it reconstructs (config keys `mae_*`).

  norm_pix_families: sensor families whose target is each patch standardised by itself (eq. 1's
    norm(.)); the others reconstruct the patches as they are (store-normalised per channel).
  tube_masking: optical sensors mask the same patch positions at every time step
    (`tokenizers.tube_masking`) instead of tokens independently.
  taxel_drop: fraction of a taxel window's taxels blanked in its *visible* tokens
    (`tokenizers.drop_taxels`: the same taxels at every time, all axes of each); the masked
    tokens' targets keep every taxel. 0 (the paper): visible tokens as they are.
  spectral_weight: weight of `losses.spectral_loss` added to each optical sensor's pixel MAE loss
    (its log amplitude spectrum of the predicted against the target patches). 0 (the paper):
    the pixel loss alone.
  summary_standardise: the summary heads' loss per target value relative to that value's
    variance over the batch (`losses.summary_loss(standardise=True)`); False: the plain MSE.
  summary_weight: the summary heads' loss's weight against the reconstruction's (1).
  encoder_l2_weight: weight of `losses.token_l2`, the mean square of the encoder's output
    tokens, added to the MAE loss of each sensor whose family is in `encoder_l2_families`. It
    keeps those encoders' outputs small (the CPU default's 0.01 ends the taxel ones at 0.7x a
    random init's norm), which makes them a better start for finetuned force (E31, E32). 0
    (the paper): no penalty.
  encoder_l2_families: the families it applies to.
  """

  norm_pix_families: tuple[str, ...] = ("optical", "taxel")
  tube_masking: bool = False
  taxel_drop: float = 0.0
  spectral_weight: float = 0.0
  summary_standardise: bool = False
  summary_weight: float = 1.0
  encoder_l2_weight: float = 0.0
  encoder_l2_families: tuple[str, ...] = ("taxel",)

  @classmethod
  def from_config(cls, config) -> "MaeSettings":
    return cls(tuple(config.mae_norm_pix_families), bool(config.mae_tube_masking),
               float(config.mae_taxel_drop), float(config.mae_spectral_weight),
               bool(config.mae_summary_standardise), float(config.mae_summary_weight),
               float(config.mae_encoder_l2_weight), tuple(config.mae_encoder_l2_families))

  def norm_pix(self, spec) -> bool:
    return spec.family in self.norm_pix_families


def mae_masks(model: HTT, sensor: str, rng, batch: int, settings: MaeSettings = MaeSettings()):
  """(keep_ids, mask_ids) of one sensor's MAE mask at its `mae_mask_ratio`."""
  spec, n = model.spec(sensor), model.num_tokens(sensor)
  if settings.tube_masking and spec.is_optical:
    time_tokens = tokenizers.token_grid(spec, model.config.image_size)[0]
    return tokenizers.tube_masking(rng, batch, time_tokens, n, spec.mae_mask_ratio)
  return tokenizers.random_masking(rng, batch, n, spec.mae_mask_ratio)


def mae_losses(model: HTT, params, x_by_sensor, rng,
               settings: MaeSettings = MaeSettings()) -> dict[str, jax.Array]:
  """Eq. (1): per-sensor masked reconstruction loss (masking and target per `settings`), plus,
  when the model has summary heads, `summary_weight` times the MSE (or, with
  `summary_standardise`, the unexplained variance) of each sensor's head against each part of
  its `HTT.summary_targets`: the window's levels and, per `ModelConfig.summary_texture`, the
  texture statistics of the whole window or of the patches the encoder saw; plus
  `encoder_l2_weight` times the mean square of the encoder's output for the families named."""
  patches, ids, seen, visible = {}, {}, {}, {}
  for sensor, x in x_by_sensor.items():
    spec = model.spec(sensor)
    patches[sensor] = tokenizers.patchify(spec, x)
    sensor_rng = _sensor_rng(rng, model, sensor)
    keep, mask = mae_masks(model, sensor, sensor_rng, patches[sensor].shape[0], settings)
    ids[sensor] = (keep, mask)
    seen[sensor] = tokenizers.gather_tokens(patches[sensor], keep)
    if settings.taxel_drop and not spec.is_optical:
      seen[sensor] = tokenizers.drop_taxels(jax.random.fold_in(sensor_rng, 1), spec, seen[sensor],
                                            settings.taxel_drop)
    visible[sensor] = model.encode_tokens(params, sensor, seen[sensor], keep)
  z_v = trunk_by_length(model, params, visible)
  out = {}
  for sensor, (keep, mask) in ids.items():
    spec = model.spec(sensor)
    pred = model.decode(params, sensor, z_v[sensor], keep, mask)
    target = tokenizers.gather_tokens(patches[sensor], mask)
    out[sensor] = losses.mae_loss(pred, target, norm_pix_target=settings.norm_pix(spec))
    if settings.spectral_weight and spec.is_optical:
      out[sensor] += settings.spectral_weight * losses.spectral_loss(
          pred, target, spec.patch_time, spec.patch_size)
    if settings.encoder_l2_weight and spec.family in settings.encoder_l2_families:
      out[sensor] += settings.encoder_l2_weight * losses.token_l2(visible[sensor])
    if model.config.summary_heads:  # the whole window's summaries, linearly from the pooled tokens
      parts = model.summary_targets(sensor, patches[sensor], keep, seen[sensor])
      out[sensor] += settings.summary_weight * losses.summary_loss(
          model.summarize(params, sensor, z_v[sensor]), parts, standardise=settings.summary_standardise)
  return out


def full_pass(model: HTT, params, x_by_sensor) -> dict[str, jax.Array]:
  """h_i = T(sg(E_i(x_i))) on all tokens; one pass per sensor serves as source (i -> j) and as
  target (j -> i)."""
  tokens = {}
  for sensor, x in x_by_sensor.items():
    patches = tokenizers.patchify(model.spec(sensor), x)
    ids = all_ids(patches.shape[0], patches.shape[1])
    # sg at the encoder output: alignment gradients never reach E_i (paper §4.2).
    tokens[sensor] = jax.lax.stop_gradient(model.encode_tokens(params, sensor, patches, ids))
  return trunk_by_length(model, params, tokens)


def align_predictions(model: HTT, params, x_by_sensor, h, rng, *, target_from_full_pass=False):
  """P_ij(h_i, z_v^j) for every ordered pair: name -> (pred [B, M, D], keep_ids, mask_ids)."""
  ids, z_v = {}, {}
  for k, (src, tgt) in enumerate(model.ordered_pairs()):
    name, spec = predictor_name(src, tgt), model.spec(tgt)
    b, n, _ = h[tgt].shape
    keep, mask = tokenizers.random_masking(jax.random.fold_in(rng, k), b, n, spec.target_mask_ratio)
    ids[name] = (src, tgt, keep, mask)
    if target_from_full_pass:
      # Literal reading (ablation only): z_v^j gathered from the full pass sees masked tokens.
      z_v[name] = tokenizers.gather_tokens(h[tgt], keep)
    else:
      patches = tokenizers.gather_tokens(tokenizers.patchify(spec, x_by_sensor[tgt]), keep)
      # sg at the encoder output: alignment gradients never reach E_j (paper §4.2).
      z_v[name] = jax.lax.stop_gradient(model.encode_tokens(params, tgt, patches, keep))
  if not target_from_full_pass:
    z_v = trunk_by_length(model, params, z_v)
  return {name: (model.predict(params, src, tgt, h[src], z_v[name], keep, mask), keep, mask)
          for name, (src, tgt, keep, mask) in ids.items()}


def align_losses(model: HTT, params, x_by_sensor, rng, *, target_from_full_pass=False):
  """Eq. (2): per-ordered-pair latent prediction loss; gradients reach only T and P_ij."""
  h = full_pass(model, params, x_by_sensor)
  preds = align_predictions(model, params, x_by_sensor, h, rng,
                            target_from_full_pass=target_from_full_pass)
  out = {}
  for src, tgt in model.ordered_pairs():
    pred, _, mask = preds[predictor_name(src, tgt)]
    # sg on the regression target prevents representation collapse (eq. 2).
    target = jax.lax.stop_gradient(tokenizers.gather_tokens(h[tgt], mask))
    out[predictor_name(src, tgt)] = losses.align_loss(pred, target)
  return out


def _mean(d):
  return sum(d.values()) / len(d)


# Parameter groups the alignment loss reaches: the encoders' outputs are under stop_gradient and
# the decoders are not on its path, so its gradient w.r.t. every other group is exactly zero
# (tests/test_step_semantics.py proves it) and is never formed.
ALIGN_GRAD_GROUPS = ("trunk", "predictors")


def make_train_step(model: HTT, tx: optax.GradientTransformation, config) -> Callable:
  """Returns the pure `train_step(state, batch, rng) -> (state, metrics)` (not yet jitted).

  config: the run's ConfigDict (total_steps, optim, mae_norm_pix_families, mae_tube_masking,
  mae_taxel_drop, mae_spectral_weight, mae_summary_standardise, mae_summary_weight,
  mae_encoder_l2_weight, mae_encoder_l2_families,
  align_weight_max, align_hold_steps, align_ramp_steps, align_target_from_full_pass,
  skip_align_when_off).

  The gradient of L = L_MAE + alpha_t * L_Align is formed as grad(L_MAE) + grad(alpha_t * L_Align),
  the second inside `lax.cond(alpha_t > 0, ...)` when skip_align_when_off. Differentiating
  through the cond instead would make the alpha_t = 0 branch materialise zero residuals for the
  whole alignment branch (measured on the CPU default at batch 32: the alpha_t = 0 step took
  357 ms of CPU instead of 268 ms).
  """
  lr_schedule = schedules.learning_rate(config.optim, config.total_steps)
  mae_settings = MaeSettings.from_config(config)
  pair_names = [predictor_name(s, t) for s, t in model.ordered_pairs()]

  def train_step(state: TrainState, batch, rng):
    rng = jax.random.fold_in(rng, state.step)  # no rng state: resume is exact
    mae_rng, align_rng = jax.random.split(rng)
    x_by_sensor = flatten_batch(model, batch)
    alpha = schedules.align_weight(state.step, weight_max=config.align_weight_max,
                                   hold_steps=config.align_hold_steps,
                                   ramp_steps=config.align_ramp_steps)

    def mae_fn(params):
      mae = mae_losses(model, params, x_by_sensor, mae_rng, mae_settings)
      return _mean(mae), mae

    (l_mae, mae), grads = jax.value_and_grad(mae_fn, has_aux=True)(state.params)
    reached = {k: state.params[k] for k in ALIGN_GRAD_GROUPS}
    frozen = {k: v for k, v in state.params.items() if k not in ALIGN_GRAD_GROUPS}

    def align_branch(reached):
      def weighted(reached):
        align = align_losses(model, {**frozen, **reached}, x_by_sensor, align_rng,
                             target_from_full_pass=config.align_target_from_full_pass)
        return alpha * _mean(align), (_mean(align), align)

      (_, (l_align, align)), g = jax.value_and_grad(weighted, has_aux=True)(reached)
      return l_align, align, g

    def align_off(reached):
      zero = jnp.zeros((), jnp.float32)
      return zero, {k: zero for k in pair_names}, jax.tree.map(jnp.zeros_like, reached)

    if config.skip_align_when_off:
      l_align, align, g_align = jax.lax.cond(alpha > 0, align_branch, align_off, reached)
    else:
      l_align, align, g_align = align_branch(reached)
    grads = dict(grads, **{k: jax.tree.map(jnp.add, grads[k], g_align[k]) for k in ALIGN_GRAD_GROUPS})
    loss = l_mae + alpha * l_align
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    # While alpha = 0 the predictors are frozen: no gradient, and no weight decay either.
    updates["predictors"] = jax.tree.map(lambda u: jnp.where(alpha > 0, u, 0), updates["predictors"])
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": loss, "mae": l_mae, "align": l_align, "alpha": alpha,
               "lr": lr_schedule(state.step), "grad_norm": optax.global_norm(grads)}
    metrics.update({f"mae/{k}": v for k, v in mae.items()})
    metrics.update({f"align/{k}": v for k, v in align.items()})
    return TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics

  return train_step
