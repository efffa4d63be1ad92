"""The packed train-state checkpoint: replicated leaves in one buffer per dtype, sharded leaves
alone, restored bit for bit onto the mesh that wrote it and onto another one.

Runs in a subprocess with 4 virtual CPU devices (a sharded leaf needs more than one device).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import flax
import jax
import pytest

REPO = Path(__file__).resolve().parents[1]


@flax.struct.dataclass
class State:
  step: jax.Array
  params: dict
  opt_state: tuple


def _state(mesh, key):
  """A small train-state-like tree: float32 params (one leaf sharded over fsdp when the mesh
  has devices for it), an int32 step and int32/float32 optimizer leaves."""
  import jax.numpy as jnp
  from jax.sharding import NamedSharding
  from jax.sharding import PartitionSpec as P

  k1, k2, k3 = jax.random.split(key, 3)
  rep = NamedSharding(mesh, P())
  fsdp = NamedSharding(mesh, P("fsdp"))
  state = State(step=jnp.int32(7),
                params={"enc": {"kernel": jax.random.normal(k1, (8, 6)),
                                "bias": jax.random.normal(k2, (6,))},
                        "trunk": {"w": jax.random.normal(k3, (4, 3))}},
                opt_state=({"count": jnp.int32(3)}, {"mu": jnp.arange(12.0).reshape(4, 3)}))
  shardings = jax.tree.map(lambda _: rep, state)
  shardings = shardings.replace(params={**shardings.params,
                                        "enc": {**shardings.params["enc"], "kernel": fsdp}})
  return jax.device_put(state, shardings)


def _child(workdir: str) -> dict:
  import grain
  import numpy as np

  from experiments.training import checkpointing, sharding

  out = {}
  mesh4 = sharding.make_mesh((("data", 2), ("fsdp", 2)))
  state = _state(mesh4, jax.random.key(0))
  it = iter(grain.MapDataset.range(10).to_iter_dataset())
  next(it)
  ckpt = checkpointing.Checkpointer(workdir, keep=2)
  ckpt.save(5, state, it, {"note": "test"})
  ckpt.close()

  saved = json.loads((Path(workdir) / "checkpoints" / "5" / "meta" / "metadata").read_text())
  out["alone"] = sorted(e["path"] for e in saved["layout"] if "alone" in e)
  out["buffers"] = sorted({e["buffer"] for e in saved["layout"] if "buffer" in e})

  want = {jax.tree_util.keystr(p): np.asarray(v)
          for p, v in jax.tree_util.tree_leaves_with_path(state)}
  out["read_leaves_equal"] = all(
      np.array_equal(want[k], v) and want[k].dtype == v.dtype
      for k, v in checkpointing.read_leaves(workdir, 5).items())
  for name, mesh in (("same_mesh", mesh4), ("one_device", sharding.make_mesh((("data", 1), ("fsdp", 1)),
                                                                           jax.devices()[:1]))):
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding),
                          _state(mesh, jax.random.key(1)))
    resumed = iter(grain.MapDataset.range(10).to_iter_dataset())
    got, step = checkpointing.restore_full(Path(workdir) / "checkpoints", target, resumed, where="t")
    leaves = jax.tree_util.tree_leaves_with_path(got)
    out[name] = {
        "step": step,
        "equal": all(np.array_equal(want[jax.tree_util.keystr(p)], np.asarray(v)) for p, v in leaves),
        "shardings_as_asked": all(v.sharding == t.sharding
                                  for (_, v), t in zip(leaves, jax.tree.leaves(target))),
        "next_element": int(next(resumed)),
    }
  return out


def test_packed_checkpoint_restores_bitwise_onto_the_same_and_another_mesh(tmp_path):
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
             PYTHONPATH=str(REPO))
  proc = subprocess.run([sys.executable, __file__, str(tmp_path)], env=env, capture_output=True,
                        text=True, timeout=300)
  assert proc.returncode == 0, proc.stderr[-3000:]
  out = json.loads(proc.stdout.strip().splitlines()[-1])
  # Only the sharded leaf is saved alone; everything replicated sits in one buffer per dtype.
  assert out["alone"] == [".params['enc']['kernel']"]
  assert out["buffers"] == ["float32", "int32"]
  assert out["read_leaves_equal"]
  for name in ("same_mesh", "one_device"):
    assert out[name] == {"step": 5, "equal": True, "shardings_as_asked": True, "next_element": 1}, name


def test_checkpoint_without_a_leaf_or_with_another_shape_fails_naming_it(tmp_path):
  import grain
  import jax.numpy as jnp

  from experiments.training import checkpointing, sharding

  mesh = sharding.make_mesh((("data", 1), ("fsdp", 1)))
  state = _state(mesh, jax.random.key(0))
  ckpt = checkpointing.Checkpointer(tmp_path, keep=1)
  ckpt.save(1, state, iter(grain.MapDataset.range(4).to_iter_dataset()), {})
  ckpt.close()
  abstract = lambda tree: jax.tree.map(
      lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)
  bigger = state.replace(opt_state=state.opt_state + ({"nu": jnp.zeros(3)},))
  reshaped = state.replace(opt_state=(state.opt_state[0], {"mu": jnp.zeros((3, 4))}))
  for other, match in ((bigger, r"not in the checkpoint.*opt_state\[2\]\['nu'\]"),
                       (reshaped, r"opt_state\[1\]\['mu'\]: checkpoint \[4, 3\] float32, train "
                                  r"state \[3, 4\] float32")):
    with pytest.raises(checkpointing.CheckpointMismatch, match=match):
      checkpointing.restore_full(tmp_path / "checkpoints", abstract(other),
                                 iter(grain.MapDataset.range(4).to_iter_dataset()), where="test")


def test_saves_back_to_back_each_keep_their_own_state(tmp_path):
  """The packing buffers are reused from one save to the next; a save started while the
  previous one is still writing must not overwrite what that one writes."""
  import grain
  import numpy as np

  from experiments.training import checkpointing, sharding

  mesh = sharding.make_mesh((("data", 1), ("fsdp", 1)))
  big = lambda s: jax.random.normal(jax.random.key(10 + s), (1024, 1024))  # 4 MB: slow to write
  states = {s: _state(mesh, jax.random.key(s)).replace(opt_state=({"big": big(s)},)) for s in (1, 2, 3)}
  ckpt = checkpointing.Checkpointer(tmp_path, keep=3)
  it = iter(grain.MapDataset.range(4).to_iter_dataset())
  buffers = []
  for s, state in states.items():
    ckpt.save(s, state, it, {})  # asynchronous: the next save starts while this one writes
    buffers.append(ckpt._buffers["float32"])
  ckpt.close()
  assert buffers[0] is buffers[1] is buffers[2]
  for s, state in states.items():
    want = {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(state)}
    got = checkpointing.read_leaves(tmp_path, s)
    assert all(np.array_equal(want[k], v) for k, v in got.items()), s


if __name__ == "__main__":
  print(json.dumps(_child(sys.argv[1])))
