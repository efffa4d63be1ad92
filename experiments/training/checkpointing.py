"""Training checkpoints: one Orbax CheckpointManager holding the train state and the Grain
iterator state together (async, keep-N, atomic: Orbax writes to a temporary directory and
renames it only once every item is complete).

Orbax's cost is per array far more than per byte (~1.8 ms of CPU each: the CPU-default state's
1,233 arrays took ~2.3 CPU-s a save, the same bytes as one array ~0.3), so the state is saved
packed: every fully replicated leaf goes into one flat buffer per dtype, and only sharded leaves
(FSDP) are saved alone, keeping their sharding. The checkpoint's meta item records where each
leaf went (`layout`), so a checkpoint restores onto any mesh.

Resume order (`restore_or_init`):
  1. the workdir's own latest checkpoint (a restarted or killed run continues);
  2. `config.resume_from`: another run's checkpoints (state + data order);
  3. `config.init_from`: parameters only, from a training checkpoint or an exported backbone
     (partial restore: modules the source lacks keep their fresh initialisation);
  4. scratch.
"""

from __future__ import annotations

import json
from pathlib import Path

import grain
import jax
import numpy as np
import orbax.checkpoint as ocp

from data_pipelines.host_memory import aligned_empty
from experiments.runtime.console import UsageError
from htt_jax import backbone as backbone_lib

# Set explicitly what read-only implies, so Orbax does not warn about each at every restore.
READ_ONLY = ocp.CheckpointManagerOptions(read_only=True, save_interval_steps=0, create=False)


class CheckpointMismatch(UsageError):
  pass


def _shapes(tree) -> dict[str, list[int]]:
  return {jax.tree_util.keystr(path): list(np.shape(leaf))
          for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def check_compatible(saved_shapes: dict, abstract_tree, where: str) -> None:
  """Raises CheckpointMismatch naming the first parameters whose presence or shape differs."""
  want = _shapes(abstract_tree)
  missing = sorted(set(want) - set(saved_shapes))
  different = sorted(k for k in want if k in saved_shapes and list(saved_shapes[k]) != want[k])
  if missing or different:
    lines = [f"{k}: checkpoint {saved_shapes[k]} vs model {want[k]}" for k in different[:5]]
    lines += [f"{k}: not in the checkpoint" for k in missing[:5]]
    raise CheckpointMismatch(f"{where} was written by another model shape ({len(different)} "
                             f"parameters differ, {len(missing)} missing; run with the config that wrote "
                             f"it, or another workdir): " + "; ".join(lines[:3]))


def checkpoint_dir(workdir) -> Path:
  return Path(workdir).expanduser().resolve() / "checkpoints"


def checkpoints_of(source) -> Path:
  """A run's checkpoint directory, given the run's workdir or the checkpoint directory itself."""
  source = Path(source).expanduser().resolve()
  return source / "checkpoints" if (source / "checkpoints").is_dir() else source


def pack(state, reuse: dict) -> tuple[dict, list[dict]]:
  """(tree to save, layout) of a train state: replicated leaves copied into one flat buffer per
  dtype ({"buffers": {dtype: array}}), sharded leaves as they are ({"alone": {name: array}}).

  The layout lists every leaf in tree order: {"path", "shape", "dtype"} and either "buffer" and
  "offset" (elements) or "alone". Blocks until the state is computed (the copy is made before
  the next step may donate its buffers). `reuse` ({dtype: host buffer}, filled on first use)
  holds the host buffers from one call to the next (a fresh 127 MB buffer costs this VM ~0.3 s
  of page faults per save). They are aligned, so on a CPU device the saved arrays are these
  buffers, not copies: the caller must not pack again while a save still reads them.
  """
  layout, parts, sizes, alone, replicated = [], {}, {}, {}, None
  for i, (path, x) in enumerate(jax.tree_util.tree_leaves_with_path(state)):
    entry = {"path": jax.tree_util.keystr(path), "shape": list(x.shape),
             "dtype": np.dtype(x.dtype).name}
    if x.sharding.is_fully_replicated:
      dtype = entry["dtype"]
      entry.update(buffer=dtype, offset=sizes.get(dtype, 0))
      sizes[dtype] = entry["offset"] + x.size
      parts.setdefault(dtype, []).append(np.asarray(x.addressable_data(0)).reshape(-1))
      replicated = x.sharding
    else:
      entry["alone"] = f"{i:05d}"
      alone[entry["alone"]] = x
    layout.append(entry)
  tree = {"alone": alone} if alone else {}
  if parts:
    buffers = {}
    for dtype, part in parts.items():
      if dtype not in reuse or reuse[dtype].size != sizes[dtype]:
        reuse[dtype] = aligned_empty(sizes[dtype], dtype)
      buffers[dtype] = np.concatenate(part, out=reuse[dtype])
    tree["buffers"] = {dtype: jax.make_array_from_callback(b.shape, replicated,
                                                           lambda index, b=b: b[index])
                       for dtype, b in buffers.items()}
  return tree, layout


def _read_leaves(manager: ocp.CheckpointManager, step: int, layout: list[dict],
                 targets: dict, where: str) -> dict:
  """{path: value} of the leaves named in `targets` ({path: abstract array with a sharding, or
  None for a numpy array}) from the packed state item of checkpoint `step`."""
  if layout is None:
    raise CheckpointMismatch(f"{where}: written before train states were saved packed (its meta "
                             f"has no layout); resume it with the htt-jax version that wrote it")
  entries = {e["path"]: e for e in layout}
  missing = sorted(set(targets) - set(entries))
  if missing:
    raise CheckpointMismatch(f"{where}: {len(missing)} leaves of the train state are not in the "
                             f"checkpoint, e.g. {missing[:3]}")
  spell = lambda shape, dtype: f"{list(shape)} {np.dtype(dtype).name}"
  different = [p for p, t in targets.items() if t is not None and
               spell(entries[p]["shape"], entries[p]["dtype"]) != spell(t.shape, t.dtype)]
  if different:
    p = different[0]
    raise CheckpointMismatch(
        f"{where}: {len(different)} leaves differ in shape or dtype, e.g. {p}: checkpoint "
        f"{spell(entries[p]['shape'], entries[p]['dtype'])}, train state "
        f"{spell(targets[p].shape, targets[p].dtype)}")
  sizes = {}
  for e in layout:
    if "buffer" in e:
      sizes[e["buffer"]] = max(sizes.get(e["buffer"], 0), e["offset"] + int(np.prod(e["shape"])))
  item, args = {}, {}
  for path, target in targets.items():
    e = entries[path]
    if "alone" in e:
      shape = jax.ShapeDtypeStruct(e["shape"], e["dtype"])
      item.setdefault("alone", {})[e["alone"]] = shape
      args.setdefault("alone", {})[e["alone"]] = (
          ocp.RestoreArgs(restore_type=np.ndarray) if target is None
          else ocp.ArrayRestoreArgs(sharding=target.sharding))
    else:
      item.setdefault("buffers", {})[e["buffer"]] = jax.ShapeDtypeStruct((sizes[e["buffer"]],),
                                                                         e["dtype"])
      args.setdefault("buffers", {})[e["buffer"]] = ocp.RestoreArgs(restore_type=np.ndarray)
  saved = manager.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
      item, restore_args=args, partial_restore=True)))["state"]
  out = {}
  for path, target in targets.items():
    e = entries[path]
    if "alone" in e:
      out[path] = saved["alone"][e["alone"]]
      continue
    size = int(np.prod(e["shape"]))
    value = saved["buffers"][e["buffer"]][e["offset"]:e["offset"] + size].reshape(e["shape"])
    out[path] = value if target is None else jax.make_array_from_callback(
        tuple(e["shape"]), target.sharding, lambda index, v=value: v[index])
  return out


def read_leaves(workdir, step: int) -> dict[str, np.ndarray]:
  """Every leaf of the train state saved at `step` in a run's workdir, by keystr path (numpy)."""
  manager = ocp.CheckpointManager(checkpoint_dir(workdir),
                                  options=READ_ONLY)
  layout = _read_meta(manager, step).get("layout")
  leaves = _read_leaves(manager, step, layout, {e["path"]: None for e in layout}, str(workdir))
  manager.close()
  return leaves


class Checkpointer:
  """Saves and restores {state, data, meta} at a step."""

  def __init__(self, workdir, *, keep: int, async_save: bool = True):
    self.directory = checkpoint_dir(workdir)
    self.manager = ocp.CheckpointManager(
        self.directory,
        options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                             enable_async_checkpointing=async_save,
                                             cleanup_tmp_directories=True))
    self._buffers = {}  # pack's host buffers, reused by every save

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def save(self, step: int, state, data_iter, meta: dict) -> None:
    self.manager.wait_until_finished()  # the previous save may still read the packing buffers
    packed, layout = pack(state, self._buffers)
    meta = dict(meta, param_shapes=_shapes(state.params), step=int(step), layout=layout)
    self.manager.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(packed),
        data=grain.checkpoint.CheckpointSave(data_iter),
        meta=ocp.args.JsonSave(meta)), force=True)

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


def _read_meta(manager: ocp.CheckpointManager, step: int) -> dict:
  return manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]


def restore_full(directory: Path, abstract_state, data_iter, *, where: str):
  """Latest checkpoint of `directory` into (state, step); restores `data_iter` in place."""
  manager = ocp.CheckpointManager(directory, options=READ_ONLY)
  step = manager.latest_step()
  if step is None:
    raise FileNotFoundError(f"{where}: no complete checkpoint in {directory}")
  meta = _read_meta(manager, step)
  where = f"{where} ({directory / str(step)})"
  check_compatible(meta["param_shapes"], abstract_state.params, where)
  targets = {jax.tree_util.keystr(p): a
             for p, a in jax.tree_util.tree_leaves_with_path(abstract_state)}
  leaves = _read_leaves(manager, step, meta.get("layout"), targets, where)
  manager.restore(step, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(data_iter)))
  manager.close()
  state = jax.tree_util.tree_unflatten(jax.tree.structure(abstract_state),
                                       [leaves[p] for p in targets])
  return state, step


def _groups(shapes: dict) -> set[str]:
  """Top-level parameter groups named in keystr paths like "['encoders']['xela']..."."""
  return {k.split("']")[0].lstrip("['") for k in shapes}


def restore_params(source, abstract_params, *, where: str):
  """Parameters from an exported backbone or a training run (its workdir or checkpoints/).

  Returns (params found: a subtree of `abstract_params`' groups, sorted group names). Shapes
  must match the model; groups the source lacks are simply not returned.
  """
  source = Path(source).expanduser().resolve()
  if backbone_lib.is_backbone(source):
    found = backbone_lib.load_backbone(source).params
  else:
    directory = checkpoints_of(source)
    manager = ocp.CheckpointManager(directory, options=READ_ONLY)
    step = manager.latest_step()
    if step is None:
      raise FileNotFoundError(f"{where}: {source} is neither a backbone nor holds a complete checkpoint")
    meta = _read_meta(manager, step)
    target = {k: abstract_params[k] for k in _groups(meta["param_shapes"]) & set(abstract_params)}
    paths = [".params" + jax.tree_util.keystr(p)
             for p, _ in jax.tree_util.tree_leaves_with_path(target)]
    leaves = _read_leaves(manager, step, meta.get("layout"),
                          dict(zip(paths, jax.tree.leaves(target))), f"{where} ({directory / str(step)})")
    manager.close()
    found = jax.tree_util.tree_unflatten(jax.tree.structure(target), [leaves[p] for p in paths])
  found = {k: v for k, v in found.items() if k in abstract_params}
  check_compatible(_shapes(found), {k: abstract_params[k] for k in found}, f"{where} ({source})")
  return found, sorted(found)


def meta_json(cfg) -> dict:
  return {"config": json.loads(cfg.to_json_best_effort())}
