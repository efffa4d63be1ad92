"""Fault injection, configs: fuzzed run configs and sensor specs fail at start, naming the key.

`config_validation.validate` is called in-process (fast); one subprocess run of
`experiments.pretrain` proves that the command line fails the same way before any work starts.
"""

import dataclasses
import json
import math
import random

import ml_collections
import pytest

from experiments.configs import htt_tiny
from experiments.training.config_validation import ConfigError, validate
from htt_jax import sensors
from tests import pretrain_runner as pr

pytestmark = pytest.mark.faults


def _leaves(node, prefix=""):
  out = {}
  for k, v in node.items():
    if isinstance(v, dict):
      out.update(_leaves(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


def _base() -> dict:
  """The tiny config as plain JSON-able data (a config file or a config.json can hold anything)."""
  return json.loads(htt_tiny.get_config().to_json_best_effort())


def _set(d: dict, key: str, value) -> None:
  *parents, leaf = key.split(".")
  for p in parents:
    d = d[p]
  d[leaf] = value


def _delete(d: dict, key: str) -> None:
  *parents, leaf = key.split(".")
  for p in parents:
    d = d[p]
  del d[leaf]


def _config(d: dict) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(d)


# Values of the wrong type for each kind of key (the kind is the tiny config's value's).
WRONG_TYPE = {
    bool: ["yes", 1, None, [True]],
    int: ["3", 2.5, None, True, [3]],
    float: ["0.1", None, True, [0.1]],
    str: [3, None, ["a"], True],
    list: ["xela", 3, None],
}

# Impossible values of the right type, per key.
IMPOSSIBLE = {
    "batch_size": [0, -4, 5],  # 5 does not split over the 2 pairs
    "total_steps": [0, -1],
    "checkpoint_every": [0, -2],
    "log_every": [0],
    "keep_checkpoints": [0],
    "figure_every": [-1],
    "align_weight_max": [-0.1, math.inf, math.nan],
    "align_hold_steps": [-1],
    "align_ramp_steps": [-5],
    "mae_mask_ratio.optical": [1.0, -0.1, math.nan],  # 0 is "the registry's"
    "mae_mask_ratio.taxel": [1.5],
    "model.dim": [0, 1, 45],  # 45: divisible by the 3 heads but odd (sin-cos positions need even)
    "model.num_heads": [0, 5],
    "model.image_size": [0, 30],  # 30 is not a multiple of the 16-pixel patches
    "model.mlp_ratio": [0.0, -1.0],
    "model.trunk_depth": [0],
    "model.decoder_depth": [-1],
    "model.dtype_mm": ["float8", "int32"],
    "model.summary_texture": ["window", "all"],  # the tiny config has no summary heads to carry it
    "model.summary_image_power": [True],  # nor a texture
    "model.summary_load_shape": [True],
    "model.taxel_tokens": ["row", ""],
    "model.taxel_time_tokens": [0, -1],
    "model.optical_patch_size": [-1, 12, 2.0],  # the tiny config's 32 px is not a multiple of 12
    "optim.peak_lr": [0.0, -1e-3, math.inf, math.nan],
    "optim.init_lr": [-1e-6],
    "optim.end_lr": [-1e-6, math.nan],
    "optim.warmup_steps": [-1],
    "optim.clip_norm": [0.0, -1.0],
    "optim.weight_decay": [-0.05],
    "optim.b1": [1.0, 1.5, -0.1],  # Adam divides by 1 - b1**t
    "optim.b2": [1.0, 2.0],
    "optim.restart_step": [-1, 200, 300],  # the tiny config's 200 steps: a restart must be inside
    "optim.restart_peak_lr": [-1e-4, math.nan],
    "optim.restart_warmup_steps": [-1],
    "data.worker_count": [-1],
    "data.prefetch": [-1],
    "data.stream_cache_mib": [-1, 1.5],
    "data.augment": ["mixup", ""],
    "data.augment_sensors": [["nope"], ["xela", "xela"], ["xela"]],  # the tiny config: augment "none"
    "mae_spectral_weight": [-1.0, math.nan],
    "mae_summary_weight": [-0.5, math.inf],
    "mae_encoder_l2_weight": [-1e-3, math.nan],
    "mae_encoder_l2_families": [["taxel", "taxel"], ["array"]],
    "mae_norm_pix_families": [["optical", "optical"], ["pixel"]],
    "data.preset": ["huge"],  # data.root is empty in the tiny config: the preset is used
    "sensors": [["xela", "nope", "tac02", "gsmini"], [], ["xela", "xela", "tac02", "gsmini"]],
    "pairs": [[], [["xela", "xela"]], [["xela", "nope"]], [["xela", "dtact9", "gsmini"]],
              [["xela", "dtact9"], ["xela", "gsmini"]]],
    "mesh": [[["data", 3], ["fsdp", 1]], [["data", -1], ["fsdp", -1]], [["data", -1]],
             [["batch", -1], ["fsdp", 1]], [["data", "x"], ["fsdp", 1]], [["data", 0], ["fsdp", 1]],
             "data"],
}


def _expect_named(d: dict, key: str, **kw) -> str:
  with pytest.raises(ConfigError) as e:
    validate(_config(d), **kw)
  message = str(e.value)
  assert message.startswith(f"config.{key}:"), (key, message)
  return message


def test_the_unmodified_configs_are_accepted():
  from experiments.configs import htt_cpu, htt_paper
  for module in (htt_tiny, htt_cpu, htt_paper):
    validate(module.get_config(), num_devices=1, process_count=1)
  validate(_config(_base()))  # the JSON round trip that export_from_workdir makes


def test_a_workdir_config_older_than_a_switch_reads_with_the_paper_value(tmp_path):
  import json

  from experiments.training.trainer import read_workdir_config
  saved = json.loads(json.dumps(htt_tiny.get_config().to_dict()))
  del saved["mae_tube_masking"], saved["mae_norm_pix_families"], saved["mae_mask_ratio"]
  del saved["mae_taxel_drop"], saved["mae_spectral_weight"], saved["data"]["augment"]
  del saved["data"]["augment_sensors"]
  del saved["mae_summary_standardise"], saved["mae_summary_weight"]
  del saved["mae_encoder_l2_weight"], saved["mae_encoder_l2_families"]
  del saved["optim"]["restart_step"], saved["optim"]["restart_peak_lr"], saved["optim"]["restart_warmup_steps"]
  del saved["model"]["summary_texture"], saved["model"]["summary_image_power"]
  del saved["model"]["summary_load_shape"], saved["model"]["taxel_tokens"], saved["model"]["taxel_time_tokens"]
  del saved["model"]["optical_patch_size"], saved["model"]["encoder_out_norm"]
  (tmp_path / "config.json").write_text(json.dumps(saved))
  cfg = read_workdir_config(tmp_path)
  validate(cfg, num_devices=1, process_count=1)
  assert cfg.mae_tube_masking is False and tuple(cfg.mae_norm_pix_families) == ("optical", "taxel")
  assert cfg.mae_mask_ratio.to_dict() == {"optical": 0.0, "taxel": 0.0} and cfg.mae_taxel_drop == 0.0
  assert cfg.mae_spectral_weight == 0.0 and cfg.data.augment == "none" and cfg.mae_summary_standardise is False
  assert tuple(cfg.data.augment_sensors) == ()
  assert cfg.mae_summary_weight == 1.0 and cfg.mae_encoder_l2_weight == 0.0
  assert tuple(cfg.mae_encoder_l2_families) == ("taxel",)
  assert cfg.model.summary_texture == "none" and cfg.model.summary_image_power is False
  assert cfg.model.summary_load_shape is False and cfg.model.taxel_tokens == "time" and cfg.model.taxel_time_tokens == 1
  assert cfg.model.optical_patch_size == 0 and cfg.model.encoder_out_norm is False
  assert cfg.optim.restart_step == 0 and cfg.optim.restart_peak_lr == 0.0
  assert cfg.model.dim == htt_tiny.get_config().model.dim  # the saved values win


@pytest.mark.parametrize("key", sorted(_leaves(_base())))
def test_every_key_with_a_wrong_type_fails_naming_it(key):
  value = _leaves(_base())[key]
  for bad in WRONG_TYPE[type(value)]:
    d = _base()
    _set(d, key, bad)
    message = _expect_named(d, key)
    assert repr(bad) in message or str(bad) in message, message


@pytest.mark.parametrize("key", sorted(IMPOSSIBLE))
def test_impossible_values_fail_naming_the_key(key):
  for bad in IMPOSSIBLE[key]:
    d = _base()
    _set(d, key, bad)
    _expect_named(d, key)


def test_unknown_and_missing_keys_fail_naming_them():
  d = _base()
  d["optim"]["lr"] = 1e-3  # a typo for peak_lr would otherwise be ignored
  message = _expect_named(d, "optim.lr")
  assert "peak_lr" in message  # lists what the group does have
  d = _base()
  d["batchsize"] = 8
  _expect_named(d, "batchsize")
  d = _base()
  d["data"]["extra"] = {"depth": 2}
  _expect_named(d, "data.extra.depth")
  d = _base()
  _delete(d, "optim.clip_norm")
  assert _expect_named(d, "optim.clip_norm") == "config.optim.clip_norm: missing"


def test_batch_not_divisible_by_the_mesh_or_processes_fails_naming_batch_size():
  d = _base()
  d["batch_size"] = 6  # 3 per pair
  validate(_config(d), num_devices=1)
  assert "mesh's 2 devices" in _expect_named(d, "batch_size", num_devices=2)
  d["batch_size"] = 4  # 2 per pair, 2 per process, 1 per pair per process
  _expect_named(d, "batch_size", num_devices=1, process_count=4)
  d["batch_size"] = 8
  d["mesh"] = [["data", 2], ["fsdp", 2]]
  assert "does not fit the 2 device(s)" in _expect_named(d, "mesh", num_devices=2)
  validate(_config(d), num_devices=4)


def test_random_fault_combinations_fail_naming_one_of_the_faulted_keys():
  """200 configs with 1-3 random faults each (seeded): the error names one of them."""
  rng = random.Random(0)
  leaves = _leaves(_base())
  keys = sorted(leaves)
  for trial in range(200):
    d = _base()
    faulted = []
    for _ in range(rng.randint(1, 3)):
      kind = rng.choice(["type", "impossible", "unknown", "missing"])
      if kind == "type":
        key = rng.choice(keys)
        _set(d, key, rng.choice(WRONG_TYPE[type(leaves[key])]))
      elif kind == "impossible":
        key = rng.choice(sorted(IMPOSSIBLE))
        _set(d, key, rng.choice(IMPOSSIBLE[key]))
      elif kind == "unknown":
        key = rng.choice(["", "model.", "optim.", "data."]) + f"typo{trial}"
        _set(d, key, rng.choice([1, 0.5, "x", True]))
      else:
        key = rng.choice(keys)
        try:
          _delete(d, key)
        except KeyError:
          continue
      faulted.append(key)
    if not faulted:
      continue
    with pytest.raises(ConfigError) as e:
      validate(_config(d))
    named = str(e.value).split(":", 1)[0].removeprefix("config.")
    assert named in faulted, (trial, faulted, str(e.value))


def _spec(**change):
  base = dict(name="fuzz", family="taxel", rate_hz=100.0, frame_shape=(12,), patch_time=4,
              mae_mask_ratio=0.6, target_mask_ratio=0.8)
  return sensors.SensorSpec(**{**base, **change})


@pytest.mark.parametrize("key", ["mae_mask_ratio", "target_mask_ratio"])
@pytest.mark.parametrize("ratio", [1.0, 0.0, -0.2, 1.5])
def test_impossible_mask_ratio_fails_naming_the_sensor_and_key(key, ratio):
  """Mask ratios are registry values: masking every token (1.0) or none (0.0) is refused."""
  with pytest.raises(ValueError, match=f"sensor 'fuzz': {key} must be in \\(0, 1\\), got {ratio}"):
    _spec(**{key: ratio})


def test_bad_sensor_specs_fail_naming_the_sensor():
  cases = [dict(family="magnetic"), dict(frame_shape=(4, 4)), dict(patch_time=3),
           dict(family="optical", frame_shape=(24, 32, 3), patch_size=0),
           dict(family="optical", frame_shape=(24, 32), patch_size=16)]
  for change in cases:
    with pytest.raises(ValueError, match="sensor 'fuzz'"):
      _spec(**change)
  # Rates and temporal patches that leave no token (or divide by zero) name the field.
  fields = [(dict(rate_hz=0.0), "rate_hz"), (dict(rate_hz=-100.0), "rate_hz"),
            (dict(rate_hz=float("nan")), "rate_hz"), (dict(rate_hz=float("inf")), "rate_hz"),
            (dict(rate_hz="100"), "rate_hz"), (dict(rate_hz=1.0), "rate_hz=1.0 gives 0 frame"),
            (dict(patch_time=0), "patch_time"), (dict(patch_time=-4), "patch_time"),
            (dict(patch_time=2.0), "patch_time"), (dict(patch_time=40), "rate_hz=100.0 gives 20 frame")]
  for change, field in fields:
    with pytest.raises(ValueError, match=f"sensor 'fuzz': {field}"):
      _spec(**change)
  # A manifest carries specs as JSON: a damaged one fails the same way when it is read back.
  d = dataclasses.asdict(sensors.get("xela"))
  d["mae_mask_ratio"] = 1.0
  with pytest.raises(ValueError, match="sensor 'xela': mae_mask_ratio"):
    sensors.spec_from_dict(d)


def test_command_line_fails_at_start_naming_the_key(tmp_path):
  """The CLI path: a batch the 2-device mesh cannot split fails before any work (the data root
  does not even exist: the config is checked first)."""
  proc = pr.run(pr.tiny_args(tmp_path / "w", tmp_path / "no_data_needed", "--config.batch_size=6"),
                devices=2, check=False)
  assert proc.returncode == 1 and "Traceback" not in proc.stderr
  assert proc.stderr.strip().splitlines()[-1] == (
      "pretrain: error: config.batch_size: 3 samples per pair are not divisible by the mesh's 2 devices")
  assert not (tmp_path / "w").exists()  # failed before anything was written
