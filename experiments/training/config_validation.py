"""Checks a run config before anything is built; every error names the offending key.

The paper config (`experiments/configs/htt_paper.py`, from which every config derives) is the
schema: a key it lacks is unknown (a typo would otherwise be ignored silently), a key it has
must be present and of its type; then each value is checked for range and consistency.
"""

from __future__ import annotations

import functools
import importlib
import math
import numbers

from experiments.runtime.console import UsageError
from htt_jax import sensors as sensor_registry


class ConfigError(UsageError):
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


def _float(cfg, key: str, low: float, high: float | None = None, *, low_open: bool = False,
           high_open: bool = False):
  value = _get(cfg, key)
  _require(isinstance(value, numbers.Real) and not isinstance(value, bool), key,
           f"must be a number, got {value!r} ({type(value).__name__})")
  _require(math.isfinite(value), key, f"must be finite, got {value}")
  ok_low = value > low if low_open else value >= low
  ok_high = high is None or (value < high if high_open else value <= high)
  _require(ok_low and ok_high, key,
           f"must be in {'(' if low_open else '['}{low}, {high if high is not None else 'inf'}"
           f"{')' if high_open or high is None else ']'}, got {value}")
  return float(value)


def _kind(value) -> str:
  if isinstance(value, bool):
    return "bool"
  if isinstance(value, numbers.Integral):
    return "int"
  if isinstance(value, numbers.Real):
    return "float"
  if isinstance(value, str):
    return "str"
  if isinstance(value, (tuple, list)):
    return "sequence"
  if hasattr(value, "items"):
    return "group"
  return type(value).__name__


def _leaves(node, prefix: str = "") -> dict:
  out = {}
  for k, v in node.items():
    if hasattr(v, "items"):
      out.update(_leaves(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


@functools.lru_cache(maxsize=1)
def _schema() -> dict | None:
  """key -> value of the paper config, or None where the experiments package is absent."""
  try:
    return _leaves(importlib.import_module("experiments.configs.htt_paper").get_config())
  except ImportError:
    return None


def _check_schema(cfg) -> None:
  schema = _schema()
  if schema is None:
    return
  have = _leaves(cfg)
  for key in sorted(set(have) - set(schema)):
    group = key.rpartition(".")[0]
    known = sorted(k for k in schema if k.rpartition(".")[0] == group)
    _require(False, key, f"unknown key (known keys{' under config.' + group if group else ''}: "
             f"{', '.join(k.rpartition('.')[2] for k in known)})")
  for key in sorted(set(schema) - set(have)):
    _require(False, key, "missing")
  # A float key takes an int (1 for 1.0); nothing else changes kind.
  for key, want in schema.items():
    expected, got = _kind(want), _kind(have[key])
    _require(want is None or got == expected or (expected == "float" and got == "int"), key,
             f"must be of type {expected} (as in htt_paper.py), got {have[key]!r} ({got})")


def _check_mesh(cfg, num_devices: int) -> None:
  from experiments.training.sharding import BATCH_AXES
  mesh = _get(cfg, "mesh")
  _require(isinstance(mesh, (tuple, list)) and
           all(isinstance(a, (tuple, list)) and len(a) == 2 for a in mesh), "mesh",
           f"must be ((axis name, size), ...), got {mesh!r}")
  names, sizes = [a[0] for a in mesh], [a[1] for a in mesh]
  _require(sorted(map(str, names)) == sorted(BATCH_AXES), "mesh",
           f"must name the axes {BATCH_AXES} once each, got {names}")
  _require(all(isinstance(n, numbers.Integral) and not isinstance(n, bool) and (n == -1 or n >= 1)
               for n in sizes) and sizes.count(-1) <= 1, "mesh",
           f"axis sizes must be positive integers, one of them may be -1, got {sizes}")
  known = math.prod(n for n in sizes if n != -1)
  _require(num_devices % known == 0 and (-1 in sizes or known == num_devices), "mesh",
           f"{tuple(map(tuple, mesh))} does not fit the {num_devices} device(s)")


def _get(cfg, key: str):
  node = cfg
  for part in key.split("."):
    if part not in node:
      raise ConfigError(f"config.{key}: missing")
    node = node[part]
  return node


def validate(cfg, *, num_devices: int = 1, process_count: int = 1) -> None:
  """Raises ConfigError naming the key for a wrong type, an impossible value or a bad shape."""
  _check_schema(cfg)
  names = list(_get(cfg, "sensors"))
  _require(len(names) > 0 and len(set(names)) == len(names), "sensors",
           f"must name each sensor once, got {names}")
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
  patch = _int(cfg, "model.optical_patch_size", 0)
  for name in names:
    spec = sensor_registry.get(name)
    if spec.is_optical:
      key = "model.optical_patch_size" if patch else "model.image_size"
      _require(image_size % (patch or spec.patch_size) == 0, key,
               f"model.image_size={image_size} is not a multiple of {name}'s patch size "
               f"{patch or spec.patch_size}")
  _require(_get(cfg, "model.dtype_mm") in ("float32", "bfloat16", "float16"), "model.dtype_mm",
           f"must be float32, bfloat16 or float16, got {_get(cfg, 'model.dtype_mm')!r}")
  texture = _get(cfg, "model.summary_texture")
  _require(texture in ("none", "window", "visible"), "model.summary_texture",
           f"must be 'none', 'window' or 'visible', got {texture!r}")
  _require(texture == "none" or _get(cfg, "model.summary_heads"), "model.summary_texture",
           "needs model.summary_heads=True (the texture is a part of the heads' target)")
  _require(not _get(cfg, "model.summary_image_power") or texture != "none", "model.summary_image_power",
           "needs model.summary_texture 'window' or 'visible' (the image power is of the same patches)")
  _require(not _get(cfg, "model.summary_load_shape") or texture != "none", "model.summary_load_shape",
           "needs model.summary_texture 'window' or 'visible' (the load shape is of the same patches)")
  _require(_get(cfg, "model.taxel_tokens") in ("time", "taxel"), "model.taxel_tokens",
           f"must be 'time' or 'taxel', got {_get(cfg, 'model.taxel_tokens')!r}")
  _int(cfg, "model.taxel_time_tokens", 1)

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
  # Adam's bias correction divides by 1 - b**t, which is 0 for b = 1.
  _float(cfg, "optim.b1", 0.0, 1.0, high_open=True)
  _float(cfg, "optim.b2", 0.0, 1.0, high_open=True)
  restart = _int(cfg, "optim.restart_step", 0)
  restart_lr = _float(cfg, "optim.restart_peak_lr", 0.0)
  _int(cfg, "optim.restart_warmup_steps", 0)
  if restart:  # 0: no restart
    total = _get(cfg, "total_steps")
    _require(restart < total, "optim.restart_step",
             f"must be below total_steps ({total}) or 0 (no restart), got {restart}")
    _require(restart_lr > 0, "optim.restart_peak_lr", "must be > 0 when optim.restart_step is set")
  for key in ("mae_norm_pix_families", "mae_encoder_l2_families"):
    families = _get(cfg, key)
    _require(all(f in ("optical", "taxel") for f in families) and len(set(families)) == len(families),
             key, f"must name each of 'optical', 'taxel' at most once, got {families!r}")
  for family in ("optical", "taxel"):
    _float(cfg, f"mae_mask_ratio.{family}", 0.0, 1.0, high_open=True)
  _float(cfg, "mae_taxel_drop", 0.0, 1.0, high_open=True)
  _float(cfg, "mae_spectral_weight", 0.0)
  _float(cfg, "mae_summary_weight", 0.0)
  _float(cfg, "mae_encoder_l2_weight", 0.0)
  _float(cfg, "align_weight_max", 0.0)
  _int(cfg, "align_hold_steps", 0)
  _int(cfg, "align_ramp_steps", 0)
  for key in ("log_every", "checkpoint_every"):
    _int(cfg, key, 1)
  _int(cfg, "keep_checkpoints", 1)
  _int(cfg, "figure_every", 0)
  _int(cfg, "data.worker_count", 0)
  _require(_get(cfg, "data.augment") in ("none", "dihedral"), "data.augment",
           f"must be 'none' or 'dihedral', got {_get(cfg, 'data.augment')!r}")
  turned = tuple(_get(cfg, "data.augment_sensors"))
  _require(len(set(turned)) == len(turned) and set(turned) <= set(seen), "data.augment_sensors",
           f"must name pretrained sensors {sorted(seen)} at most once each, got {turned!r}")
  _require(not turned or _get(cfg, "data.augment") == "dihedral", "data.augment_sensors",
           f"names the sensors data.augment = 'dihedral' turns, but data.augment is "
           f"{_get(cfg, 'data.augment')!r}")
  _int(cfg, "data.read_threads", 1)
  _int(cfg, "data.prefetch", 0)
  _int(cfg, "data.stream_cache_mib", 0)
  _check_mesh(cfg, num_devices)
  if not _get(cfg, "data.root"):
    from data_pipelines.sim.simulator import PRESETS  # the default data is simulated from a preset
    _require(_get(cfg, "data.preset") in PRESETS, "data.preset",
             f"unknown preset {_get(cfg, 'data.preset')!r} (presets: {sorted(PRESETS)}); it names "
             f"the simulated dataset used when config.data.root is empty")
