"""Embeddings of raw tactile windows: the public API for policies (DESIGN §9).

    import htt_jax
    backbone = htt_jax.load_backbone("runs/htt_cpu/backbone")
    z = htt_jax.encode(backbone, "gsmini", frames_4xHxWx3_uint8, reference=ref_HxWx3_uint8)  # [192]

A raw window is what the sensor delivers in 0.2 s: optical `[..., T, H, W, 3]` uint8 (T = 4 at
20 Hz, any H x W: frames are resized to the backbone's input side), taxel `[..., T, C]` float
(xela 20 x 48, tac02 40 x 75). The non-contact reference frame is subtracted and the backbone's
normalisation statistics applied with `htt_jax.preprocess.preprocess_window`, exactly as
in pretraining and in the probes; then T(E_i(x)) runs jitted on all tokens. `pool=True` returns
the mean over tokens `[..., D]` (what the probes' heads see), `pool=False` the tokens
`[..., N, D]`. Nothing here imports training code (optimizer, step, data pipeline).
"""

from __future__ import annotations

import functools
import sys
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from htt_jax.backbone import Backbone, load_backbone
from htt_jax.model.htt import HTT, embed
from htt_jax.preprocess import preprocess_window
from htt_jax.sensors import SensorSpec

DEFAULT_BATCH = 64


def single_sensor_model(model: HTT, sensor: str) -> HTT:
  """The model reduced to one sensor: what embedding `sensor` depends on. Jitted functions are
  cached on it, so backbones with different sensor sets (and Scratch) share their compiles."""
  return HTT(model.config, (model.spec(sensor),), ())


def embedding_fn(model: HTT, sensor: str, pool):
  """jit(params, x [B, *window]) -> [B, D] (pool) or [B, N, D]; one compile per batch size.

  `params` is {'encoders': {sensor: ...}, 'trunk': ...} (see `sensor_params`). `pool` may also
  be a function of the tokens [B, N, D] run inside the jit (another pooling); compiles are
  cached on it, so pass the same (module-level) object each time.
  """
  return _embedding_fn(single_sensor_model(model, sensor), sensor, _pool_fn(pool))


def _mean_tokens(tokens_BxNxD):
  return tokens_BxNxD.mean(axis=1)


def _all_tokens(tokens_BxNxD):
  return tokens_BxNxD


def _pool_fn(pool):
  """True: the mean over tokens; False: every token; a function of [B, N, D]: itself."""
  return pool if callable(pool) else _mean_tokens if pool else _all_tokens


@functools.lru_cache(maxsize=64)
def _embedding_fn(model: HTT, sensor: str, pool_fn):

  def fn(params, x):
    return pool_fn(embed(model, params, sensor, x).astype(jnp.float32))

  return jax.jit(fn)


def sensor_params(params: dict, sensor: str) -> dict:
  """The part of a backbone's params that embeds `sensor`: its encoder and the trunk."""
  if sensor not in params["encoders"]:
    raise KeyError(f"the backbone has no encoder for sensor {sensor!r}; it has "
                   f"{sorted(params['encoders'])} (see experiments.adapt for new sensors)")
  return {"encoders": {sensor: params["encoders"][sensor]}, "trunk": params["trunk"]}


def _bucket(n: int, batch_size: int) -> int:
  """Padded batch size: the next power of two, at most batch_size (few distinct compiles)."""
  return min(batch_size, 1 << max(n - 1, 0).bit_length())


def embed_preprocessed(model: HTT, params: dict, sensor: str, x, *, pool=True,
                       batch_size: int = DEFAULT_BATCH) -> np.ndarray:
  """Embeddings of model-ready windows x [n, *model.window_shape(sensor)] -> float32 numpy.

  Runs in chunks of `batch_size`, each padded to a power of two so that a policy's
  single-window calls and a probe's big batches reuse a handful of compiled shapes.
  """
  x = np.asarray(x, np.float32)
  if x.shape[1:] != model.window_shape(sensor):
    raise ValueError(f"sensor {sensor!r}: model-ready windows must be [n, "
                     f"{', '.join(map(str, model.window_shape(sensor)))}], got {x.shape}")
  fn = embedding_fn(model, sensor, pool)
  p = sensor_params(params, sensor)
  out = []
  for i in range(0, len(x), batch_size):
    chunk = x[i:i + batch_size]
    size = _bucket(len(chunk), batch_size)
    if size > len(chunk):
      chunk = np.concatenate([chunk, np.zeros((size - len(chunk),) + chunk.shape[1:], chunk.dtype)])
    out.append(np.asarray(fn(p, chunk))[:min(batch_size, len(x) - i)])
  if not out:
    tokens = np.zeros((0, model.num_tokens(sensor), model.config.dim), np.float32)
    return np.asarray(_pool_fn(pool)(tokens), np.float32)
  return np.concatenate(out)


def expected_window(spec: SensorSpec, image_size: int) -> str:
  """Human-readable expected raw window of `spec` (for error messages)."""
  t = spec.frames_per_window
  if spec.is_optical:
    h, w, _ = spec.frame_shape
    return (f"[..., {t}, H, W, 3] uint8 ({t} frames = 0.2 s at {spec.rate_hz:g} Hz; nominal H x W "
            f"= {h} x {w}, any size is resized to {image_size} x {image_size})")
  return (f"[..., {t}, {spec.channels}] float ({t} frames = 0.2 s at {spec.rate_hz:g} Hz, "
          f"{spec.channels} channels)")


def check_window(spec: SensorSpec, window: np.ndarray, image_size: int) -> tuple[int, ...]:
  """Validates a raw window batch; returns its leading (batch) shape."""
  want = expected_window(spec, image_size)
  nd = 4 if spec.is_optical else 2
  bad_shape = window.ndim < nd or window.shape[-nd] != spec.frames_per_window
  if spec.is_optical:
    bad_shape = bad_shape or window.shape[-1] != 3 or min(window.shape[-3:-1], default=0) < 1
    bad_dtype = window.dtype != np.uint8
  else:
    bad_shape = bad_shape or window.shape[-1] != spec.channels
    bad_dtype = not np.issubdtype(window.dtype, np.floating)
  if bad_shape:
    raise ValueError(f"sensor {spec.name!r}: expected a raw window {want}, got shape {window.shape}")
  if bad_dtype:
    raise TypeError(f"sensor {spec.name!r}: expected a raw window {want}, got dtype {window.dtype}")
  return window.shape[:-nd]


def _check_reference(spec: SensorSpec, reference: np.ndarray, frame_shape, lead) -> np.ndarray:
  """Reference [*frame] or [*lead, *frame] -> [n, *frame]."""
  n = int(np.prod(lead, dtype=np.int64))
  if reference.shape == tuple(frame_shape):
    return np.broadcast_to(reference, (n,) + reference.shape)
  if reference.shape == tuple(lead) + tuple(frame_shape):
    return reference.reshape((n,) + tuple(frame_shape))
  raise ValueError(f"sensor {spec.name!r}: the reference must be one non-contact frame "
                   f"{tuple(frame_shape)} or one per window {tuple(lead) + tuple(frame_shape)}, got "
                   f"{reference.shape}")


def _frames_and_reference(sensor: str, window, reference):
  """Accepts an array (with `reference`), or a stored window (`.frames`, `.reference` by sensor)."""
  if hasattr(window, "frames") and hasattr(window, "reference"):
    if sensor not in window.frames:
      raise KeyError(f"the window has no frames of sensor {sensor!r}; it has {sorted(window.frames)}")
    frames = window.frames[sensor]
    if reference is None:
      reference = window.reference[sensor]
    return np.asarray(frames), np.asarray(reference)
  if reference is None:
    raise ValueError(f"sensor {sensor!r}: pass reference= (the sensor's non-contact frame); it is "
                     f"subtracted from every frame before the model sees the window")
  return np.asarray(window), np.asarray(reference)


def encode(backbone: Backbone | str | Path, sensor: str, window, *, reference=None,
           pool: bool = True, batch_size: int = DEFAULT_BATCH) -> np.ndarray:
  """Embeds raw windows of one sensor with a pretrained backbone.

  Args:
    backbone: a loaded `Backbone` (load it once with `htt_jax.load_backbone`) or its directory.
    sensor: the sensor the windows come from; the backbone must have its encoder.
    window: optical `[..., T, H, W, 3]` uint8 or taxel `[..., T, C]` float (any leading batch
      axes), or a stored window (`hpt_store.HPTDataset.read_window(...)`, which carries its
      reference).
    reference: the non-contact frame `[H, W, 3]` / `[C]` (shared) or one per window
      `[..., H, W, 3]` / `[..., C]`; default: the one stored with `window`.
    pool: mean over tokens (`[..., D]`) or all tokens (`[..., N, D]`).
    batch_size: windows per jitted call.

  Returns:
    float32 numpy `[..., D]` or `[..., N, D]`.

  Raises:
    ValueError / TypeError naming the sensor and the expected shape for a malformed window.
  """
  if not isinstance(backbone, Backbone):
    backbone = load_backbone(backbone)
  model = backbone.model
  spec = model.spec(sensor)
  if sensor not in backbone.norm_stats:
    raise KeyError(f"the backbone has no normalisation statistics for sensor {sensor!r}")
  frames, ref = _frames_and_reference(sensor, window, reference)
  image_size = model.config.image_size
  lead = check_window(spec, frames, image_size)
  frame_shape = frames.shape[len(lead) + 1:]
  if spec.is_optical and ref.dtype != np.uint8:
    raise TypeError(f"sensor {sensor!r}: the reference must be uint8 like the frames, got {ref.dtype}")
  refs = _check_reference(spec, ref, frame_shape, lead)
  flat = frames.reshape((-1,) + frames.shape[len(lead):])
  mean, std = backbone.norm_stats[sensor]
  x = np.stack([preprocess_window(spec, f, r, mean, std, image_size) for f, r in zip(flat, refs)]) \
      if len(flat) else np.zeros((0,) + model.window_shape(sensor), np.float32)
  z = embed_preprocessed(model, backbone.params, sensor, x, pool=pool, batch_size=batch_size)
  return z.reshape(tuple(lead) + z.shape[1:])


class _CallableModule(types.ModuleType):
  """`htt_jax.encode` names both this module and its function. Whichever the package attribute
  holds (a submodule import rebinds it to the module), `htt_jax.encode(...)` embeds."""

  def __call__(self, *args, **kwargs):
    return encode(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
