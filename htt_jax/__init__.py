"""HTT in JAX: the Heterogeneous Tactile Transformer.

Public API (imported on first use, so `import htt_jax` stays light and pulls in no training code):
  htt_jax.load_backbone(path) -> Backbone   an exported backbone (encoders + trunk)
  htt_jax.encode(backbone, sensor, window, *, reference=None, pool=True)   embeddings for policies

The model library, and only that; it imports no other package of this project:
  sensors       the sensor registry (a sensor is data: SensorSpec)
  model/        tokenizers, positions, blocks, encoders, trunk, decoders, predictors, HTT
  pretraining/  losses, schedules, optimizer, the one jitted train_step, flops
  preprocess    the input contract shared by the data pipeline and encode
  backbone      export / load of encoders + trunk
  encode        embeddings of raw windows for policies
"""

_LAZY = {"encode": ("htt_jax.encode", "encode"),
         "load_backbone": ("htt_jax.backbone", "load_backbone")}

__all__ = sorted(_LAZY)


def __getattr__(name):
  if name in _LAZY:
    import importlib
    module, attr = _LAZY[name]
    value = getattr(importlib.import_module(module), attr)
    # `htt_jax.encode` the submodule and `htt_jax.encode` the function share a name: bind the
    # function so later lookups (after the submodule import set the attribute) get it too.
    globals()[name] = value
    return value
  raise AttributeError(f"module 'htt_jax' has no attribute {name!r}")


def __dir__():
  return sorted(list(globals()) + list(_LAZY))
