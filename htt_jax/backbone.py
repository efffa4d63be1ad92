"""The exported backbone: encoders + trunk, with everything needed to use them.

A backbone directory holds
  params/        an Orbax checkpoint of {'encoders': {sensor: ...}, 'trunk': ...}
  backbone.json  model config, sensor specs, pairs, per-sensor normalisation statistics,
                 provenance (training config, step)
It is written to a temporary directory and renamed into place. Loading it needs no training
code (no optimizer, no step, no data pipeline).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import jax
import numpy as np

from htt_jax import sensors as sensor_registry
from htt_jax.model.htt import BACKBONE_KEYS, HTT, ModelConfig

BACKBONE_FORMAT = "htt-backbone/1"


@dataclasses.dataclass(frozen=True)
class Backbone:
  """A loaded backbone: `model` (module definitions), `params` (encoders + trunk), and the
  normalisation statistics {sensor: (mean [C], std [C])} of the data it was trained on."""

  model: HTT
  params: dict
  norm_stats: dict
  info: dict

  @property
  def sensors(self) -> list[str]:
    return [s.name for s in self.model.specs]


def is_backbone(path) -> bool:
  return (Path(path) / "backbone.json").is_file()


def _barrier(name: str) -> None:
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices(name)


def export_backbone(path, model: HTT, params, norm_stats: dict, provenance: dict) -> Path:
  """Writes params['encoders'] and params['trunk'] plus metadata to `path` atomically.

  In a multi-process run every process calls this with host copies of the parameters (Orbax
  writes them once); process 0 writes the metadata and renames the directory into place.
  """
  path = Path(path).expanduser().resolve()
  tmp = path.parent / f".{path.name}.tmp"
  primary = jax.process_index() == 0
  if primary:
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
  _barrier("export_backbone:start")
  tree = jax.tree.map(np.asarray, {k: params[k] for k in BACKBONE_KEYS})
  import orbax.checkpoint as ocp  # here, not at the top: `import htt_jax.encode` stays free of Orbax

  with ocp.StandardCheckpointer() as ckptr:
    ckptr.save(tmp / "params", tree)
    ckptr.wait_until_finished()
  if primary:
    info = {
        "format": BACKBONE_FORMAT,
        "model": dataclasses.asdict(model.config),
        "sensors": [dataclasses.asdict(s) for s in model.specs],
        "pairs": [list(p) for p in model.pairs],
        "norm_stats": {s: {"mean": np.asarray(m).tolist(), "std": np.asarray(sd).tolist()}
                       for s, (m, sd) in norm_stats.items()},
        "provenance": provenance,
    }
    (tmp / "backbone.json").write_text(json.dumps(info, indent=1))
    if path.exists():
      shutil.rmtree(path)
    os.replace(tmp, path)
  _barrier("export_backbone:done")
  return path


def load_backbone(path) -> Backbone:
  """Loads an exported backbone; unknown sensors in it are registered from their stored specs."""
  path = Path(path).expanduser().resolve()
  meta_path = path / "backbone.json"
  if not meta_path.is_file():
    raise FileNotFoundError(f"{path}: not a backbone (no backbone.json)")
  info = json.loads(meta_path.read_text())
  if info.get("format") != BACKBONE_FORMAT:
    raise ValueError(f"{meta_path}: format {info.get('format')!r}, expected {BACKBONE_FORMAT!r}")
  specs = []
  for d in info["sensors"]:
    spec = sensor_registry.spec_from_dict(d)
    if spec.name not in sensor_registry.names():
      sensor_registry.register(spec)
    specs.append(spec)
  model = HTT(ModelConfig(**info["model"]), tuple(specs), tuple(tuple(p) for p in info["pairs"]))
  abstract = jax.eval_shape(lambda: model.init(jax.random.key(0), with_heads=False))
  import orbax.checkpoint as ocp  # here, not at the top: `import htt_jax.encode` stays free of Orbax

  with ocp.StandardCheckpointer() as ckptr:
    params = ckptr.restore(path / "params", abstract)
  norm = {s: (np.asarray(v["mean"], np.float32), np.asarray(v["std"], np.float32))
          for s, v in info["norm_stats"].items()}
  return Backbone(model=model, params=params, norm_stats=norm, info=info)
