"""Training checkpoints: one Orbax CheckpointManager holding the train state and the Grain
iterator state together (async, keep-N, atomic: Orbax writes to a temporary directory and
renames it only once every item is complete).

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

from htt_jax import backbone as backbone_lib


class CheckpointMismatch(ValueError):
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
                             f"parameters differ, {len(missing)} missing): " + "; ".join(lines))


def checkpoint_dir(workdir) -> Path:
  return Path(workdir).expanduser().resolve() / "checkpoints"


def checkpoints_of(source) -> Path:
  """A run's checkpoint directory, given the run's workdir or the checkpoint directory itself."""
  source = Path(source).expanduser().resolve()
  return source / "checkpoints" if (source / "checkpoints").is_dir() else source


class Checkpointer:
  """Saves and restores {state, data, meta} at a step."""

  def __init__(self, workdir, *, keep: int, async_save: bool = True):
    self.directory = checkpoint_dir(workdir)
    self.manager = ocp.CheckpointManager(
        self.directory,
        options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                             enable_async_checkpointing=async_save,
                                             cleanup_tmp_directories=True))

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def save(self, step: int, state, data_iter, meta: dict) -> None:
    meta = dict(meta, param_shapes=_shapes(state.params), step=int(step))
    self.manager.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state),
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
  manager = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(read_only=True))
  step = manager.latest_step()
  if step is None:
    raise FileNotFoundError(f"{where}: no complete checkpoint in {directory}")
  check_compatible(_read_meta(manager, step)["param_shapes"], abstract_state.params,
                   f"{where} ({directory / str(step)})")
  restored = manager.restore(step, args=ocp.args.Composite(
      state=ocp.args.StandardRestore(abstract_state),
      data=grain.checkpoint.CheckpointRestore(data_iter)))
  manager.close()
  return restored["state"], step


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
    manager = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(read_only=True))
    step = manager.latest_step()
    if step is None:
      raise FileNotFoundError(f"{where}: {source} is neither a backbone nor holds a complete checkpoint")
    groups = _groups(_read_meta(manager, step)["param_shapes"]) & set(abstract_params)
    target = {"params": {k: abstract_params[k] for k in groups}}
    restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
        target, restore_args=ocp.checkpoint_utils.construct_restore_args(target),
        partial_restore=True)))
    manager.close()
    found = restored["state"]["params"]
  found = {k: v for k, v in found.items() if k in abstract_params}
  check_compatible(_shapes(found), {k: abstract_params[k] for k in found}, f"{where} ({source})")
  return found, sorted(found)


def meta_json(cfg) -> dict:
  return {"config": json.loads(cfg.to_json_best_effort())}
