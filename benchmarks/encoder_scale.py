"""How large a backbone's encoder outputs are against random weights', and how finetuning goes
when they are scaled down (issue 18, E31); prints JSON.

  python -m benchmarks.encoder_scale --backbone B --data D [--sensors xela,tac02]
  python -m benchmarks.encoder_scale --backbone B --data D --scale 0.44 --lr 3e-4 --seeds 3
  python -m benchmarks.encoder_scale --backbone B --data D --sensors dtact9 --task classification --scale 0.3

For each sensor, on its task's training windows (the first 1,024; force unless --task): the
mean norm and the participation ratio ((sum of eigenvalues)^2 / sum of squares, the number of
directions the variance spreads over) of the encoder's output tokens and of the trunk's, for the
backbone and for the same architecture at random init (the probes' Scratch, seed 0). With
--scale c, also the task's finetuned headline metric (`experiments.probe --protocol cpu`, --lr in
its place) of the backbone whose sensor encoder has its patch projection and every block's output
projections multiplied by c, so that its output tokens shrink by about c (the fixed positions,
added before the blocks, do not scale). A diagnosis, not a protocol: nothing else in the
project rescales an encoder.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from experiments.evaluation.probe.metrics import HEADLINE  # numpy only: the CLI stays light

WINDOWS = 1024


def scaled_encoder(params: dict, sensor: str, c: float) -> dict:
  """`params` with `sensor`'s patch projection and each block's attention and MLP output
  projections (kernels and biases) multiplied by c; nothing else changes (new dicts, the input
  is not modified)."""
  import jax

  def scale(tree):
    return jax.tree.map(lambda a: a * c, tree)

  enc = dict(params["encoders"][sensor])
  enc["patch_embed"] = scale(enc["patch_embed"])
  for name in [k for k in enc if k.startswith("block")]:
    block = dict(enc[name])
    block["attn"] = {**block["attn"], "out": scale(block["attn"]["out"])}
    block["mlp"] = {**block["mlp"], "fc2": scale(block["mlp"]["fc2"])}
    enc[name] = block
  return {**params, "encoders": {**params["encoders"], sensor: enc}}


def participation_ratio(x: np.ndarray) -> float:
  x = x - x.mean(0)
  lam = np.clip(np.linalg.eigvalsh(x.T @ x / len(x)), 0.0, None)
  return float(lam.sum() ** 2 / (lam ** 2).sum())


def token_stats(model, params, sensor: str, x: np.ndarray) -> dict:
  """Mean token norm and participation ratio after the encoder and after the trunk."""
  import jax.numpy as jnp

  from benchmarks.readout import depth_tokens

  tokens = depth_tokens(model, params, sensor, jnp.asarray(x))
  out = {}
  for where, z in (("encoder", tokens["enc"]), ("trunk", tokens["final"])):
    tokens = np.asarray(z).reshape(-1, z.shape[-1])
    out[where] = {"token_norm": round(float(np.linalg.norm(tokens, axis=1).mean()), 3),
                  "participation_ratio": round(participation_ratio(tokens), 2)}
  return out


def run(backbone_dir: str, data_dir: str, sensors, scale: float | None = None, lr: float | None = None,
        seeds: int = 3, task: str = "force") -> dict:
  import dataclasses

  from experiments.evaluation.probe.data import load_task
  from experiments.evaluation.probe.run import backbone_method, probe, protocol_config, scratch_model, scratch_params
  from htt_jax.backbone import load_backbone

  bb = load_backbone(backbone_dir)
  metric = HEADLINE[task][0]
  out = {"backbone": str(backbone_dir), "data": str(data_dir), "task": task, "sensors": {}}
  for sensor in sensors:
    data = load_task(data_dir, task, sensor, image_size=bb.model.config.image_size,
                     norm_stats=bb.norm_stats[sensor])
    x = np.asarray(data.train.x[:WINDOWS])
    random = scratch_model(bb.model.config, bb.model.spec(sensor))
    row = {"pretrained": token_stats(bb.model, bb.params, sensor, x),
           "random": token_stats(random, scratch_params(random, 0), sensor, x)}
    if scale is not None:
      params = scaled_encoder(bb.params, sensor, scale)
      method = dataclasses.replace(backbone_method(bb, sensor, f"encoder x{scale:g}"),
                                   params_for_seed=lambda seed, p=params: p)
      cfg = protocol_config("cpu", "finetune", task, bb.model.spec(sensor).is_optical, lr=lr)
      result, _ = probe(method, data, cfg, list(range(seeds)), log=lambda *a: None)
      row["scaled"] = {"scale": scale, "lr": cfg.lr, "steps": cfg.steps,
                       "scaled_tokens": token_stats(bb.model, params, sensor, x),
                       metric: result["summary"][metric]["values"],
                       "train_loss_last": result["summary"]["train_loss_last"]["values"]}
    out["sensors"][sensor] = row
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--backbone", required=True, help="exported backbone directory")
  p.add_argument("--data", required=True, help="HPT store directory")
  p.add_argument("--sensors", default="xela,tac02", help="comma-separated sensors")
  p.add_argument("--task", default="force", choices=tuple(HEADLINE),
                 help="the task whose windows and finetuning are used")
  p.add_argument("--scale", type=float, default=None, help="also finetune the task with the encoder output x this")
  p.add_argument("--lr", type=float, default=None, help="finetuning lr (default: --protocol cpu's)")
  p.add_argument("--seeds", type=int, default=3, help="finetuning seeds (with --scale)")
  p.add_argument("--out", default=None, help="also write the JSON here")
  a = p.parse_args(argv)
  if a.scale is not None and not a.scale > 0:
    p.error(f"--scale must be > 0, got {a.scale}")
  result = run(a.backbone, a.data, a.sensors.split(","), a.scale, a.lr, a.seeds, a.task)
  text = json.dumps(result, indent=1)
  print(text)
  if a.out:
    from experiments.runtime import files
    files.write_text_atomic(a.out, text + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
