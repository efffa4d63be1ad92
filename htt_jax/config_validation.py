"""Checks a run config before anything is built; every error names the offending key."""

from __future__ import annotations

import numbers

from htt_jax import sensors as sensor_registry


class ConfigError(ValueError):
  pass


def _require(ok: bool, key: str, message: str):
  if not ok:
    raise ConfigError(f"config.{key}: {message}")


def _int(cfg, key: str, minimum: int):
  value = _get(cfg, key)
  _require(isinstance(value, numbers.Integral) and not isinstance(value, bool), key,
           f"must be an integer, got {value!r} ({type(value).__name__})")
  _require(value >= minimum, key, f"must be >= {minimum}, got {value}")
  return int(value)


def _float(cfg, key: str, low: float, high: float | None = None, *, low_open: bool = False):
  value = _get(cfg, key)
  _require(isinstance(value, numbers.Real) and not isinstance(value, bool), key,
           f"must be a number, got {value!r} ({type(value).__name__})")
  ok_low = value > low if low_open else value >= low
  _require(ok_low and (high is None or value <= high), key,
           f"must be in {'(' if low_open else '['}{low}, {high if high is not None else 'inf'}], got {value}")
  return float(value)


def _get(cfg, key: str):
  node = cfg
  for part in key.split("."):
    if part not in node:
      raise ConfigError(f"config.{key}: missing")
    node = node[part]
  return node


def validate(cfg, *, num_devices: int = 1, process_count: int = 1) -> None:
  """Raises ConfigError naming the key for a wrong type, an impossible value or a bad shape."""
  names = list(_get(cfg, "sensors"))
  for name in names:
    _require(name in sensor_registry.names(), "sensors",
             f"unknown sensor {name!r}; registered: {sensor_registry.names()}")
  pairs = [tuple(p) for p in _get(cfg, "pairs")]
  _require(len(pairs) > 0, "pairs", "needs at least one pair")
  seen = []
  for pair in pairs:
    _require(len(pair) == 2 and pair[0] != pair[1], "pairs", f"{pair} is not a pair of two sensors")
    for s in pair:
      _require(s in names, "pairs", f"sensor {s!r} of pair {pair} is not in config.sensors")
      _require(s not in seen, "pairs", f"sensor {s!r} is in more than one pair")
      seen.append(s)

  dim = _int(cfg, "model.dim", 2)
  heads = _int(cfg, "model.num_heads", 1)
  _require(dim % heads == 0, "model.num_heads", f"model.dim={dim} is not divisible by {heads} heads")
  _require(dim % 2 == 0, "model.dim", f"{dim} must be even (sin-cos positions)")
  for key in ("optical_encoder_depth", "taxel_encoder_depth", "trunk_depth", "decoder_depth",
              "predictor_depth"):
    _int(cfg, f"model.{key}", 0 if key != "trunk_depth" else 1)
  _float(cfg, "model.mlp_ratio", 0.0, low_open=True)
  image_size = _int(cfg, "model.image_size", 1)
  for name in names:
    spec = sensor_registry.get(name)
    if spec.is_optical:
      _require(image_size % spec.patch_size == 0, "model.image_size",
               f"{image_size} is not a multiple of {name}'s patch size {spec.patch_size}")
  _require(_get(cfg, "model.dtype_mm") in ("float32", "bfloat16", "float16"), "model.dtype_mm",
           f"must be float32, bfloat16 or float16, got {_get(cfg, 'model.dtype_mm')!r}")

  batch = _int(cfg, "batch_size", 1)
  per_pair, rem = divmod(batch, len(pairs))
  _require(rem == 0, "batch_size", f"{batch} is not divisible by the {len(pairs)} pairs")
  _require(per_pair % num_devices == 0, "batch_size",
           f"{per_pair} samples per pair are not divisible by the mesh's {num_devices} devices")
  _require(batch % process_count == 0 and (batch // process_count) % len(pairs) == 0, "batch_size",
           f"{batch} does not split evenly over {process_count} processes x {len(pairs)} pairs")
  _int(cfg, "total_steps", 1)

  _float(cfg, "optim.peak_lr", 0.0, low_open=True)
  _float(cfg, "optim.init_lr", 0.0)
  _float(cfg, "optim.end_lr", 0.0)
  _int(cfg, "optim.warmup_steps", 0)
  _float(cfg, "optim.clip_norm", 0.0, low_open=True)
  _float(cfg, "optim.weight_decay", 0.0)
  _float(cfg, "optim.b1", 0.0, 1.0)
  _float(cfg, "optim.b2", 0.0, 1.0)
  _float(cfg, "align_weight_max", 0.0)
  _int(cfg, "align_hold_steps", 0)
  _int(cfg, "align_ramp_steps", 0)
  for key in ("log_every", "checkpoint_every"):
    _int(cfg, key, 1)
  _int(cfg, "keep_checkpoints", 1)
  _int(cfg, "figure_every", 0)
  _int(cfg, "data.worker_count", 0)
  _int(cfg, "data.prefetch", 0)
