"""Device mesh and sharding rules (DESIGN §10).

The mesh comes from config (`(("data", -1), ("fsdp", 1))`): batches are split over every device
(both axes), parameters and optimizer state are sharded over "fsdp" by a rule (the largest
dimension divisible by the axis size) and replicated over "data". Moving to FSDP edits the
config, not the code.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

BATCH_AXES = ("data", "fsdp")


def make_mesh(mesh_config, devices=None) -> Mesh:
  """(("data", -1), ("fsdp", n)) -> Mesh; -1 takes the devices the other axes leave."""
  devices = list(devices if devices is not None else jax.devices())
  names = [name for name, _ in mesh_config]
  if sorted(names) != sorted(BATCH_AXES):
    raise ValueError(f"config.mesh must name the axes {BATCH_AXES}, got {names}")
  sizes = [int(size) for _, size in mesh_config]
  known = math.prod(s for s in sizes if s != -1)
  if sizes.count(-1) > 1 or known <= 0 or len(devices) % known:
    raise ValueError(f"config.mesh={tuple(mesh_config)} does not fit {len(devices)} devices")
  sizes = [len(devices) // known if s == -1 else s for s in sizes]
  if math.prod(sizes) != len(devices):
    raise ValueError(f"config.mesh={tuple(mesh_config)} needs {math.prod(sizes)} devices, "
                     f"there are {len(devices)}")
  return jax.make_mesh(tuple(sizes), tuple(names), devices=devices,
                       axis_types=(jax.sharding.AxisType.Auto,) * len(names))


def param_spec(shape, fsdp_size: int) -> P:
  """Shard the largest dimension divisible by the fsdp axis; replicate small or odd leaves."""
  if fsdp_size <= 1 or not shape:
    return P()
  for dim in np.argsort(shape)[::-1]:
    if shape[dim] % fsdp_size == 0 and shape[dim] >= fsdp_size:
      spec = [None] * len(shape)
      spec[dim] = "fsdp"
      return P(*spec)
  return P()


def state_shardings(mesh: Mesh, abstract_state):
  """NamedShardings for every leaf of a (abstract) train state."""
  fsdp = mesh.shape["fsdp"]
  return jax.tree.map(lambda x: NamedSharding(mesh, param_spec(getattr(x, "shape", ()), fsdp)),
                      abstract_state)


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (sample) axis split over every device."""
  return NamedSharding(mesh, P(BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def global_batch(mesh: Mesh, local_batch):
  """Assembles per-process numpy batches into global jax.Arrays on the mesh."""
  sharding = batch_sharding(mesh)
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), local_batch)
