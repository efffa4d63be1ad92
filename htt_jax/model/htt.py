"""The HTT model: per-sensor encoders and decoders, a shared trunk, cross-sensor predictors.

Parameters are one explicit pytree (DESIGN §3):
  {'encoders': {sensor: ...}, 'trunk': ..., 'decoders': {sensor: ...},
   'predictors': {'src->tgt': ...}}
Each box is its own pure Flax module applied to its own sub-tree, so a backbone is simply
`{'encoders', 'trunk'}` and gradient blocking is visible in the step.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from htt_jax import sensors as sensor_registry
from htt_jax.model import summaries, tokenizers
from htt_jax.model.decoders import Decoder
from htt_jax.model.encoders import Encoder
from htt_jax.model.predictors import Predictor
from htt_jax.model.trunk import Trunk
from htt_jax.sensors import SensorSpec

BACKBONE_KEYS = ("encoders", "trunk")


def predictor_name(src: str, tgt: str) -> str:
  return f"{src}->{tgt}"


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Architecture hyper-parameters (paper appendix "Architecture")."""

  dim: int = 192
  num_heads: int = 3
  mlp_ratio: float = 4.0
  optical_encoder_depth: int = 3
  taxel_encoder_depth: int = 2
  trunk_depth: int = 9
  decoder_depth: int = 3
  predictor_depth: int = 3
  image_size: int = 224
  dtype_mm: str = "float32"
  # Not in the paper (False): a linear head per sensor from the mean of its visible trunk tokens
  # to the window's levels (`summaries.levels`), trained with the MAE loss (`params['summaries']`).
  summary_heads: bool = False
  # Not in the paper ("none"); with summary_heads only: the heads also predict texture statistics
  # (`summaries.texture`: spectra, sorted loads, vibration) of the whole window ("window") or
  # of the patches the encoder saw ("visible").
  summary_texture: str = "none"
  # Not in the paper (False); with summary_texture only: an optical sensor's head also predicts
  # the radial power spectrum of the grey image of the same patches (`summaries.image_power`).
  summary_image_power: bool = False
  # Not in the paper (False); with summary_texture only: a taxel sensor's head also predicts the
  # shape of the normal load over the taxels it saw, without its level or scale
  # (`summaries.load_shape`).
  summary_load_shape: bool = False
  # Not in the paper ("time": a taxel token is 4 frames of every channel): "taxel" makes a taxel
  # sensor's tokens its taxels, each token one taxel's (x, y, z) over the window's
  # frames / taxel_time_tokens frames, placed on the taxel grid (`SensorSpec.taxel_tokens`).
  taxel_tokens: str = "time"
  taxel_time_tokens: int = 1
  # Not in the paper (0: the registry's 16 px for every optical sensor): the side in pixels of
  # an optical sensor's spatial patches, so that image_size and tokens per window vary apart.
  optical_patch_size: int = 0
  # Not in the paper (False): each encoder ends in a layer norm, so every sensor's tokens enter
  # the trunk at the same scale however large pretraining made its encoder's outputs.
  encoder_out_norm: bool = False

  def __post_init__(self):
    if self.taxel_tokens not in ("time", "taxel"):
      raise ValueError(f"model.taxel_tokens must be 'time' or 'taxel', got {self.taxel_tokens!r}")
    if not (isinstance(self.taxel_time_tokens, int) and self.taxel_time_tokens >= 1):
      raise ValueError(f"model.taxel_time_tokens must be an integer >= 1, got {self.taxel_time_tokens!r}")
    if not (isinstance(self.optical_patch_size, int) and self.optical_patch_size >= 0):
      raise ValueError(f"model.optical_patch_size must be an integer >= 0 (0: the registry's), got "
                       f"{self.optical_patch_size!r}")

  @classmethod
  def from_config(cls, cfg) -> "ModelConfig":
    """From an ml_collections `config.model` (extra keys there are an error)."""
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(cfg.keys()) - fields
    if unknown:
      raise ValueError(f"config.model has unknown keys {sorted(unknown)}; known: {sorted(fields)}")
    return cls(**{k: cfg[k] for k in cfg.keys()})

  def encoder_depth(self, spec: SensorSpec) -> int:
    return self.optical_encoder_depth if spec.is_optical else self.taxel_encoder_depth

  def tokenized(self, spec: SensorSpec) -> SensorSpec:
    """The sensor as this model tokenizes it (idempotent): an optical sensor's spec with
    optical_patch_size when it is set; with taxel_tokens="taxel", a taxel sensor's spec with one
    token per taxel and taxel_time_tokens of them along time."""
    if spec.is_optical:
      return dataclasses.replace(spec, patch_size=self.optical_patch_size or spec.patch_size)
    if self.taxel_tokens == "time" or spec.taxel_tokens == "taxel":
      return spec
    frames = spec.frames_per_window
    if frames % self.taxel_time_tokens:
      raise ValueError(f"sensor {spec.name!r}: {frames} frames per window do not split into "
                       f"model.taxel_time_tokens={self.taxel_time_tokens} taxel tokens")
    return dataclasses.replace(spec, taxel_tokens="taxel", patch_time=frames // self.taxel_time_tokens)


@dataclasses.dataclass(frozen=True)
class HTT:
  """Module definitions and pure functions over the parameter pytree."""

  config: ModelConfig
  specs: tuple[SensorSpec, ...]
  pairs: tuple[tuple[str, str], ...] = ()

  def __post_init__(self):
    if self.config.dim % self.config.num_heads:
      raise ValueError(f"model.dim={self.config.dim} is not divisible by model.num_heads="
                       f"{self.config.num_heads}")
    object.__setattr__(self, "specs", tuple(self.config.tokenized(s) for s in self.specs))
    for spec in self.specs:
      if spec.is_optical:
        spec.num_tokens(self.config.image_size)  # validates the image size against the patching

  @classmethod
  def create(cls, config: ModelConfig, sensor_names, pairs=(), mae_mask_ratio=None) -> "HTT":
    """mae_mask_ratio: {family: ratio}, the MAE mask ratio of that family's sensors instead of
    their registry entries'."""
    ratios = dict(mae_mask_ratio or {})
    specs = tuple(sensor_registry.get(s) for s in sensor_names)
    specs = tuple(dataclasses.replace(s, mae_mask_ratio=ratios[s.family]) if s.family in ratios else s
                  for s in specs)
    return cls(config, specs, tuple(tuple(p) for p in pairs))

  # --- module definitions ---------------------------------------------------------------
  @property
  def dtype_mm(self) -> Any:
    return jnp.dtype(self.config.dtype_mm)

  def spec(self, sensor: str) -> SensorSpec:
    for s in self.specs:
      if s.name == sensor:
        return s
    raise KeyError(f"model has no sensor {sensor!r}; it has {[s.name for s in self.specs]}")

  def _common(self):
    c = self.config
    return dict(dim=c.dim, num_heads=c.num_heads, mlp_ratio=c.mlp_ratio, dtype_mm=self.dtype_mm)

  def encoder_module(self, sensor: str) -> Encoder:
    spec = self.spec(sensor)
    return Encoder(spec, self._image_size(spec), depth=self.config.encoder_depth(spec),
                   out_norm=self.config.encoder_out_norm, **self._common())

  def trunk_module(self) -> Trunk:
    return Trunk(depth=self.config.trunk_depth, **self._common())

  def decoder_module(self, sensor: str) -> Decoder:
    spec = self.spec(sensor)
    return Decoder(spec, self._image_size(spec), depth=self.config.decoder_depth, **self._common())

  def summary_targets(self, sensor: str, patches_BxNxP, keep_BxK, seen_BxKxP) -> list:
    """What the sensor's summary head predicts, as a list of parts [B, width]: the window's
    levels and, per `ModelConfig.summary_texture`, the texture statistics (and, with
    `summary_image_power`, an optical window's image power; with `summary_load_shape`, a taxel
    window's load shape) of the whole window (`patches`) or
    of the patches the encoder saw (`keep`: their ids, `seen`: them) (`summaries`)."""
    spec = self.spec(sensor)
    parts = [summaries.levels(patches_BxNxP, spec)]
    texture = self.config.summary_texture
    if texture == "none":
      return parts
    texture_parts = summaries.texture(patches_BxNxP if texture == "window" else seen_BxKxP, spec)
    parts += texture_parts
    if self.config.summary_image_power and spec.is_optical:
      visible = None if texture == "window" else tokenizers.id_mask(keep_BxK, patches_BxNxP.shape[1])
      parts.append(summaries.image_power(patches_BxNxP, spec, self.config.image_size, visible))
    if self.config.summary_load_shape and not spec.is_optical:
      parts.append(summaries.load_shape_of_sorted(texture_parts[0], spec))  # the texture's sorted levels
    return parts

  def summary_dim(self, sensor: str) -> int:
    """Width of `summary_targets`' parts together (the patches seen are those an MAE mask keeps:
    with taxel_tokens="taxel" the texture's width is their number)."""
    spec = self.spec(sensor)
    n = self.num_tokens(sensor)
    k = n if self.config.summary_texture == "window" else n - tokenizers.num_masked(n, spec.mae_mask_ratio)
    window = jax.ShapeDtypeStruct((1, n, spec.patch_dim()), jnp.float32)
    seen = jax.ShapeDtypeStruct((1, k, spec.patch_dim()), jnp.float32)
    ids = jax.ShapeDtypeStruct((1, k), jnp.int32)
    parts = jax.eval_shape(functools.partial(self.summary_targets, sensor), window, ids, seen)
    return sum(part.shape[1] for part in parts)

  def summary_module(self, sensor: str) -> nn.Dense:
    return nn.Dense(self.summary_dim(sensor), dtype=jnp.float32)

  def predictor_module(self, src: str, tgt: str) -> Predictor:
    spec = self.spec(tgt)
    return Predictor(spec, self._image_size(spec), depth=self.config.predictor_depth, **self._common())

  def _image_size(self, spec: SensorSpec):
    return self.config.image_size if spec.is_optical else None

  def num_tokens(self, sensor: str) -> int:
    spec = self.spec(sensor)
    return spec.num_tokens(self._image_size(spec))

  def window_shape(self, sensor: str) -> tuple[int, ...]:
    """Model input shape of one window, without the batch axis."""
    spec = self.spec(sensor)
    if spec.is_optical:
      return (spec.frames_per_window, self.config.image_size, self.config.image_size, 3)
    return (spec.frames_per_window, spec.channels)

  def ordered_pairs(self) -> list[tuple[str, str]]:
    return sensor_registry.ordered_pairs(self.pairs)

  # --- initialisation -------------------------------------------------------------------
  def init(self, rng, *, with_heads: bool = True) -> dict:
    """Returns the parameter pytree. with_heads=False gives the backbone only."""
    d = self.config.dim
    params = {"encoders": {}, "trunk": None}
    keys = iter(jax.random.split(rng, 2 + 2 * len(self.specs) + 2 * len(self.pairs)))
    one = jnp.zeros((1, 1), jnp.int32)
    for spec in self.specs:
      patches = jnp.zeros((1, 1, spec.patch_dim()), jnp.float32)
      params["encoders"][spec.name] = self.encoder_module(spec.name).init(next(keys), patches, one)["params"]
    params["trunk"] = self.trunk_module().init(next(keys), jnp.zeros((1, 1, d)))["params"]
    if not with_heads:
      return params
    params["decoders"] = {
        s.name: self.decoder_module(s.name).init(next(keys), jnp.zeros((1, 1, d)), one, one)["params"]
        for s in self.specs}
    params["predictors"] = {
        predictor_name(src, tgt): self.predictor_module(src, tgt).init(
            next(keys), jnp.zeros((1, 1, d)), jnp.zeros((1, 1, d)), one, one)["params"]
        for src, tgt in self.ordered_pairs()}
    if self.config.summary_heads:
      summary_keys = jax.random.split(jax.random.fold_in(rng, 1), len(self.specs))
      params["summaries"] = {s.name: self.summary_module(s.name).init(k, jnp.zeros((1, d)))["params"]
                             for s, k in zip(self.specs, summary_keys)}
    return params

  # --- pure forward functions -----------------------------------------------------------
  def encode_tokens(self, params, sensor, patches_BxKxP, ids_BxK):
    """E_i on the tokens `ids` -> [B, K, D]."""
    return self.encoder_module(sensor).apply({"params": params["encoders"][sensor]},
                                             patches_BxKxP, ids_BxK)

  def trunk(self, params, tokens_BxLxD):
    return self.trunk_module().apply({"params": params["trunk"]}, tokens_BxLxD)

  def decode(self, params, sensor, z_BxKxD, keep_ids_BxK, mask_ids_BxM):
    return self.decoder_module(sensor).apply({"params": params["decoders"][sensor]},
                                             z_BxKxD, keep_ids_BxK, mask_ids_BxM)

  def summarize(self, params, sensor, z_BxKxD):
    """The summary head on the mean of a sensor's trunk tokens -> [B, summary_dim]."""
    return self.summary_module(sensor).apply({"params": params["summaries"][sensor]},
                                             z_BxKxD.astype(jnp.float32).mean(axis=1))

  def predict(self, params, src, tgt, source_BxSxD, z_BxKxD, keep_ids_BxK, mask_ids_BxM):
    return self.predictor_module(src, tgt).apply(
        {"params": params["predictors"][predictor_name(src, tgt)]},
        source_BxSxD, z_BxKxD, keep_ids_BxK, mask_ids_BxM)


def all_ids(batch: int, num_tokens: int):
  """[B, N] token ids 0..N-1 for a full pass."""
  return jnp.broadcast_to(jnp.arange(num_tokens, dtype=jnp.int32), (batch, num_tokens))


def count_params(tree) -> int:
  return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def param_counts(params) -> dict[str, int]:
  """Parameter count per module group and per sub-module."""
  out = {}
  for group, sub in params.items():
    if group == "trunk":
      out["trunk"] = count_params(sub)
      continue
    for name, tree in sub.items():
      out[f"{group}/{name}"] = count_params(tree)
    out[group] = count_params(sub)
  out["backbone"] = sum(out[k] for k in BACKBONE_KEYS)
  out["total"] = count_params(params)
  return out


def embed(model: HTT, params, sensor: str, x, *, block_encoder_grad: bool = False):
  """T(E_i(x)) on all tokens of a model-ready window batch: [B, *window] -> [B, N, D].

  With block_encoder_grad, the encoder output is wrapped in stop_gradient (paper §4.2: "we
  block alignment gradients at the encoder outputs").
  """


  patches = tokenizers.patchify(model.spec(sensor), x)
  tokens = model.encode_tokens(params, sensor, patches, all_ids(patches.shape[0], patches.shape[1]))
  if block_encoder_grad:
    tokens = jax.lax.stop_gradient(tokens)
  return model.trunk(params, tokens)
