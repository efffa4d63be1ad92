"""Where does what the raw signal holds get lost? Linear probes of one task and sensor on several
feature sets of the same windows; prints JSON.

  python -m benchmarks.readout --data DIR --backbone DIR [--sensors xela,gsmini]
      [--tasks classification,force] [--seeds 3] [--sets backbone/mean,random/mean] [--out F.json]
  python -m benchmarks.readout --compare SEED0.json SEED1.json SEED2.json [--random R.json ...]

Feature sets, each probed with the project's validated linear probe (`train_linear`: AdamW,
weight decay chosen on the val fold, test fold reported; a seed sets head init and batch order)
or, with --probe ridge (force only), a closed-form ridge with lambda chosen on the val fold:
  raw_stored   `experiments.evaluation.raw_features.stored_features` of the stored windows (full
               resolution; `benchmarks.sim_learnability`'s baselines);
  raw_input    the same statistics of what the model is fed (resized, then un-normalised back to
               reference-subtracted units): the gap to raw_stored is what the input loses;
  raw_channels the model's input summarised per channel: taxel, each channel's mean and standard
               deviation over the window; optical, the window's mean and standard deviation over
               time, average-pooled to 8 x 8 x 3 (positions kept, nothing pose-invariant);
  <net>/<readout>, net = backbone or random (the same architecture at init; seed 0, or seeds
               0..N-1 with --random_inits N, every init probed with every seed):
               mean     mean over tokens of T(E_i(x)) (the probes' read-out);
               max      max over tokens of T(E_i(x));
               meanmax  both, concatenated;
               meanstd  the mean and the standard deviation over tokens, concatenated (how much
                        each feature varies across the window: an energy, blind to phase);
               encoder  mean over tokens of E_i(x), before the trunk;
               prenorm  mean over tokens of the last trunk block's output, before the trunk's
                        final layer norm (which sets every token's scale to one);
               embed    mean over tokens of the encoder's linear patch projection alone (before
                        its positions and blocks): what the first layer keeps linearly;
               masked   as in pretraining: only the tokens an MAE mask leaves (the sensor's
                        mae_mask_ratio) through E_i and T, mean-pooled, averaged over 4 masks
                        (fixed draws): does the trunk pool what it was trained on better?
  target/<part> the summary heads' target parts of the whole window (`htt_jax.model.summaries`;
               no network): levels, texture, power (optical only): what a head that fitted its
               target perfectly would hand the probe.
With --target_r2, every network feature set is also asked how much of the target parts it holds
linearly: a ridge from the features to each part (`target_slices`: taxel texture split into its
sorted loads, the z axis's alone and its shape, and its vibration), lambda on the val fold, and the test fold's
R^2 over the part's dimensions together (1: the part is a linear function of the features; 0: no
better than its mean). The probe reads the features, so what they do not hold it cannot read.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import sim_learnability
from experiments.evaluation import raw_features
from experiments.evaluation.probe import metrics as probe_metrics
from experiments.evaluation.probe import run as probes
from experiments.evaluation.probe.data import TaskData, load_task
from experiments.evaluation.probe.train import default_config, pool_tokens, train_linear
from experiments.runtime.files import write_json_atomic
from htt_jax.backbone import load_backbone
from htt_jax.encode import sensor_params, single_sensor_model
from htt_jax.model import blocks, summaries, tokenizers
from htt_jax.model.htt import HTT, all_ids

READOUTS = ("mean", "max", "meanmax", "meanstd", "encoder", "prenorm", "embed", "masked")
MASKED_DRAWS = 4
TARGET_PARTS = ("levels", "texture", "power")
RIDGE_LAMBDAS = tuple(10.0 ** k for k in range(-3, 6))


def depth_tokens(model: HTT, params, sensor: str, x) -> dict:
  """Float32 tokens [B, N, D] of one sensor's windows at every depth (traceable): `embed` (the
  encoder's linear patch projection alone, before its positions and blocks), `enc` (the encoder's
  output), `t0` .. `t{trunk_depth-1}` (each trunk block's output) and `final` (after the trunk's
  layer norm)."""
  patches = tokenizers.patchify(model.spec(sensor), x)
  enc = model.encode_tokens(params, sensor, patches, all_ids(patches.shape[0], patches.shape[1]))
  final, state = model.trunk_module().apply(
      {"params": params["trunk"]}, enc, capture_intermediates=lambda mdl, _: isinstance(mdl, blocks.Block))
  proj = params["encoders"][sensor]["patch_embed"]
  tokens = {"embed": patches @ proj["kernel"] + proj["bias"], "enc": enc}
  tokens |= {f"t{i}": state["intermediates"][f"block{i}"]["__call__"][0] for i in range(model.config.trunk_depth)}
  tokens["final"] = final
  return {k: t.astype(jnp.float32) for k, t in tokens.items()}


@functools.lru_cache(maxsize=8)
def _readout_fn(model: HTT, sensor: str, masked: bool):
  def fn(params, x):
    t = depth_tokens(model, params, sensor, x)
    z = t["final"]
    mean, mx = z.mean(1), z.max(1)
    return {"mean": mean, "max": mx, "meanmax": jnp.concatenate([mean, mx], -1),
            "meanstd": pool_tokens(z, "meanstd"), "encoder": t["enc"].mean(1),
            "prenorm": t[f"t{model.config.trunk_depth - 1}"].mean(1), "embed": t["embed"].mean(1),
            **({"masked": masked_pool(model, params, sensor, x)} if masked else {})}
  return jax.jit(fn)


def masked_pool(model: HTT, params, sensor: str, x, draws: int = MASKED_DRAWS):
  """[B, D]: mean over `draws` fixed MAE masks of the mean of T(E_i(visible tokens))."""
  spec = model.spec(sensor)
  patches = tokenizers.patchify(spec, x)
  b, n, _ = patches.shape
  pooled = []
  for k in range(draws):
    keep, _ = tokenizers.random_masking(jax.random.key(k), b, n, spec.mae_mask_ratio)
    z = model.trunk(params, model.encode_tokens(params, sensor, tokenizers.gather_tokens(patches, keep), keep))
    pooled.append(z.astype(jnp.float32).mean(1))
  return jnp.mean(jnp.stack(pooled), axis=0)


def batched(fn, params, x: np.ndarray, batch: int) -> dict[str, np.ndarray]:
  """fn(params, x_batch) -> {name: [b, F]} over all of x, padded to whole batches (one compile)."""
  parts = []
  for i in range(0, len(x), batch):
    chunk = x[i:i + batch]
    pad = batch - len(chunk)
    if pad:
      chunk = np.concatenate([chunk, np.zeros((pad,) + chunk.shape[1:], chunk.dtype)])
    out = jax.device_get(fn(params, chunk))
    parts.append({k: v[:batch - pad] for k, v in out.items()})
  return {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}


def readouts(model: HTT, params, sensor: str, x: np.ndarray, batch: int = 128,
             masked: bool = False) -> dict[str, np.ndarray]:
  """{readout: [n, F]} for model-ready windows x ("masked", 4 more trunk passes, if asked)."""
  fn = _readout_fn(single_sensor_model(model, sensor), sensor, masked)
  return batched(fn, sensor_params(params, sensor), x, batch)


@functools.lru_cache(maxsize=8)
def _target_fn(spec, image_size: int | None):
  def fn(_, x):
    patches = tokenizers.patchify(spec, x)
    out = {"levels": summaries.levels(patches, spec),
           "texture": jnp.concatenate(summaries.texture(patches, spec), axis=-1)}
    if spec.is_optical:
      out["power"] = summaries.image_power(patches, spec, image_size)
    return out
  return jax.jit(fn)


def target_parts(spec, image_size: int | None, x: np.ndarray, batch: int = 128) -> dict[str, np.ndarray]:
  """{part: [n, F]}: the summary heads' target parts of model-ready windows x, every token seen."""
  return batched(_target_fn(spec, image_size if spec.is_optical else None), None, x, batch)


def target_slices(spec, parts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """`target_parts`' parts, with a taxel window's texture ([sorted channel means by axis (C),
  channel std (C)], `summaries.texture`) also split into `sorted`, `sorted_z` (the normal axis's
  sorted loads, what `sim_learnability` reads a taxel object from), `load_shape` (those without
  their level and scale, `summaries.load_shape`) and `vibration`."""
  out = dict(parts)
  if not spec.is_optical:
    half = parts["texture"].shape[1] // 2
    sorted_loads = parts["texture"][:, :half]
    out["sorted"], out["vibration"] = sorted_loads, parts["texture"][:, half:]
    if spec.channels % 3 == 0:
      out["sorted_z"] = sorted_loads[:, 2::3]
      out["load_shape"] = np.asarray(summaries.load_shape_of_sorted(sorted_loads, spec))
  return out


def ridge_r2(f_train, y_train, f_val, y_val, f_eval, y_eval) -> float:
  """Test R^2 of `fit_ridge` from features to targets (lambda by val mean squared error): the
  fraction of the targets' test variance, all dimensions together, that the ridge explains."""
  pred, _ = fit_ridge(f_train, y_train, f_val, y_val, f_eval, val_error=lambda p, y: np.mean((p - y) ** 2))
  return float(1.0 - ((pred - y_eval) ** 2).sum() / ((y_eval - y_eval.mean(0)) ** 2).sum())


def _mean_abs_error(pred, y):
  return np.abs(pred - y).mean()


def fit_ridge(f_train, y_train, f_val, y_val, f_eval, lambdas=RIDGE_LAMBDAS, val_error=_mean_abs_error):
  """Closed-form ridge on features standardised with the training fold's statistics, targets
  standardised per axis, lambda chosen by `val_error(predictions, y_val)` on the val fold (mean
  absolute error unless given).

  Returns (predictions for f_eval, lambda)."""
  mu, sd = f_train.mean(0), f_train.std(0) + 1e-6
  z_tr, z_val, z_ev = ((np.asarray(f, np.float64) - mu) / sd for f in (f_train, f_val, f_eval))
  y_mu, y_sd = y_train.mean(0), y_train.std(0) + 1e-12

  def predict(w, z):
    return np.concatenate([z, np.ones((len(z), 1))], 1) @ w * y_sd + y_mu

  best = None
  for lam in lambdas:
    w = sim_learnability.ridge(z_tr, (y_train - y_mu) / y_sd, l2=lam)
    err = val_error(predict(w, z_val), y_val)
    if best is None or err < best[0]:
      best = (err, w, lam)
  return predict(best[1], z_ev), best[2]


def ridge_classify(f_train, y_train, f_val, y_val, f_eval, n_classes: int, lambdas=RIDGE_LAMBDAS):
  """A ridge classifier: `fit_ridge` on one-hot labels, lambda by val top-1 error; returns
  (predicted classes for f_eval, lambda). Deterministic, for screening many feature sets fast."""
  onehot = np.eye(n_classes)
  pred, lam = fit_ridge(f_train, onehot[y_train], f_val, onehot[y_val], f_eval, lambdas,
                        val_error=lambda p, y: np.mean(p.argmax(1) != y.argmax(1)))
  return pred.argmax(1), lam


def probe_features(data: TaskData, feats: dict[str, np.ndarray], seeds, probe: str = "linear") -> dict:
  metric = probe_metrics.HEADLINE[data.task.name][0]
  if probe == "ridge":  # deterministic: no seeds
    if data.task.name != "force":
      raise ValueError(f"--probe ridge reads the regression task (force), not {data.task.name!r}")
    if "val" not in feats:
      raise ValueError(f"--probe ridge chooses lambda on the val fold; {data.sensor!r} {data.task.name} has none")
    y_pred, lam = fit_ridge(feats["train"], data.train.y, feats["val"], data.val.y, feats["test"])
    every = probe_metrics.force_metrics(data.test.y, y_pred)  # per axis, shear and normal too
    return {"metric": metric, "mean": every[metric], "std": 0.0, "values": [every[metric]],
            "dim": int(feats["train"].shape[1]), "lambda": float(lam), "metrics": every}
  cfg = default_config("linear")
  runs = [train_linear(data, feats["train"], feats["test"], cfg, seed, feats_val=feats.get("val"))
          for seed in seeds]
  values = [r["metrics"][metric] for r in runs]
  return {"metric": metric, "mean": float(np.mean(values)), "std": float(np.std(values)),
          "values": [float(v) for v in values], "dim": int(feats["train"].shape[1]),
          "weight_decays": [r["weight_decay"] for r in runs]}


def feature_set_names() -> list[str]:
  return (["raw_stored", "raw_input", "raw_channels"] + [f"target/{p}" for p in TARGET_PARTS]
          + [f"{n}/{r}" for n in ("backbone", "random") for r in READOUTS])


def run(data_dir, backbone_dir, sensors, tasks, seeds, sets=None, log=print, random_inits: int = 1,
        probe: str = "linear", target_r2: bool = False) -> dict:
  """Probes every feature set of `feature_set_names()`, or only those named in `sets`, with the
  project's linear probe or (probe="ridge", force only) a closed-form ridge (`fit_ridge`).
  With target_r2, each network set's result also has `target_r2`: {part: test R^2 of a ridge from
  it to that target part} (`target_slices`, `ridge_r2`; random/* sets averaged over inits).

  random/<readout> reads `random_inits` initialisations (seeds 0..n-1) of the architecture, each
  probed with every seed; its mean and std are over all of them, `init_means` per init."""
  wanted = list(sets or feature_set_names())
  unknown = sorted(set(wanted) - set(feature_set_names()))
  if unknown:
    raise ValueError(f"unknown feature sets {unknown}; known: {feature_set_names()}")
  bb = load_backbone(backbone_dir)
  out = {"data": str(data_dir), "backbone": str(backbone_dir), "seeds": list(seeds), "random_inits": random_inits,
         "probe": probe, "image_size": bb.model.config.image_size, "results": {}}
  for task in tasks:
    for sensor in sensors:
      t0 = time.perf_counter()
      data = load_task(data_dir, task, sensor, image_size=bb.model.config.image_size,
                       norm_stats=bb.norm_stats[sensor])
      folds = {"train": data.train, "test": data.test, **({"val": data.val} if data.val else {})}
      spec = bb.model.spec(sensor)
      raw = probes.raw_method()
      feats = {}
      if "raw_stored" in wanted:
        feats["raw_stored"] = {k: raw.features(data, k) for k in folds}
      if "raw_input" in wanted:
        feats["raw_input"] = {k: raw_features.input_features(spec, f.x, bb.norm_stats[sensor])
                              for k, f in folds.items()}
      if "raw_channels" in wanted:
        feats["raw_channels"] = {k: raw_features.channel_features(spec, f.x) for k, f in folds.items()}
      if target_r2 and "val" not in folds:
        raise ValueError(f"--target_r2 chooses lambda on the val fold; {sensor!r} {task} has none")
      if target_r2 or any(name.startswith("target/") for name in wanted):
        per_fold = {k: target_parts(spec, bb.model.config.image_size, f.x) for k, f in folds.items()}
        for part in per_fold["train"]:
          feats[f"target/{part}"] = {k: v[part] for k, v in per_fold.items()}
        targets = {k: target_slices(spec, v) for k, v in per_fold.items()}

      def r2_of(name: str) -> dict[str, float]:
        f = feats[name]
        return {part: ridge_r2(f["train"], targets["train"][part], f["val"], targets["val"][part],
                               f["test"], targets["test"][part]) for part in targets["train"]}

      def add_readouts(kind: str, net: str, params):  # kind: backbone / random; net names the features
        masked = f"{kind}/masked" in wanted
        per_fold = {k: readouts(bb.model, params, sensor, f.x, masked=masked) for k, f in folds.items()}
        for r in READOUTS:
          if f"{kind}/{r}" in wanted:
            feats[f"{net}/{r}"] = {k: v[r] for k, v in per_fold.items()}

      if any(name.startswith("backbone/") for name in wanted):
        add_readouts("backbone", "backbone", bb.params)
      if any(name.startswith("random/") for name in wanted):
        for i in range(random_inits):
          add_readouts("random", f"random@{i}",
                       probes.scratch_params(probes.scratch_model(bb.model.config, spec), i))
      res = {}
      for name in wanted:
        if name.startswith("target/") and name not in feats:
          continue  # target/power of a taxel sensor: no image
        if not name.startswith("random/"):
          res[name] = probe_features(data, feats[name], seeds, probe)
          if target_r2 and name.startswith("backbone/"):
            res[name]["target_r2"] = r2_of(name)
          continue
        inits = [probe_features(data, feats[f"random@{i}/{name.split('/')[1]}"], seeds, probe)
                 for i in range(random_inits)]
        if target_r2:
          r2s = [r2_of(f"random@{i}/{name.split('/')[1]}") for i in range(random_inits)]
          r2 = {part: float(np.mean([r[part] for r in r2s])) for part in r2s[0]}
        values = [v for r in inits for v in r["values"]]
        res[name] = {**inits[0], "mean": float(np.mean(values)), "std": float(np.std(values)),
                     "values": values, "init_means": [r["mean"] for r in inits],
                     **({"weight_decays": [w for r in inits for w in r["weight_decays"]]}
                        if probe == "linear" else
                        {"metrics": {k: float(np.mean([r["metrics"][k] for r in inits]))
                                     for k in inits[0]["metrics"]}}),
                     **({"target_r2": r2} if target_r2 else {})}
      out["results"][f"{task}/{sensor}"] = res
      log(f"{task}/{sensor} ({time.perf_counter() - t0:.0f} s): " + ", ".join(
          f"{name} {r['mean']:.3g}±{r['std']:.2g}" + (
              " R2 " + " ".join(f"{p}={v:.2f}" for p, v in r["target_r2"].items()) if "target_r2" in r else "")
          for name, r in res.items()))
  return out


def markdown(res: dict) -> str:
  """One row per task/sensor, one column per feature set: mean ± std over seeds."""
  keys = list(next(iter(res["results"].values())))
  lines = ["| task/sensor | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
  for name, row in res["results"].items():
    digits = 3 if row[keys[0]]["metric"].startswith("mae") else 1
    lines.append(f"| {name} | " + " | ".join(f"{row[k]['mean']:.{digits}f}±{row[k]['std']:.{digits}f}"
                                              for k in keys) + " |")
  return "\n".join(lines)


def compare(results: list[dict], random_from: list[dict] = ()) -> str:
  """Backbones of several pretraining seeds against random weights: for every task/sensor and
  read-out, the mean ± std (ddof 1) over `results` (readout JSONs) of backbone/<readout>, the
  random/<readout> mean of the first JSON of `random_from` + `results` that has it (only its
  random/* sets are read), and the gap (positive: the backbone is better)."""
  cells = list(results[0]["results"])
  pools = sorted({name.split("/")[1] for r in results for row in r["results"].values() for name in row
                  if name.startswith("backbone/")}, key=READOUTS.index)
  lines = ["| task/sensor | read-out | backbone, mean ± std (seeds) | random | gap |", "|---|---|---|---|---|"]
  for cell in cells:
    for pool in pools:
      values = [r["results"][cell][f"backbone/{pool}"]["mean"] for r in results
                if f"backbone/{pool}" in r["results"].get(cell, {})]
      rnd = next((r["results"][cell][f"random/{pool}"] for r in list(random_from) + results
                  if f"random/{pool}" in r["results"].get(cell, {})), None)
      if not values:
        continue
      lower = probe_metrics.HEADLINE[cell.split("/")[0]][1]
      digits = 3 if lower else 1
      mean, std = probe_metrics.mean_std(values)
      if rnd is None:
        baseline = gap = "—"
      else:
        baseline = f"{rnd['mean']:.{digits}f} ± {rnd.get('std', 0.0):.{digits}f}"
        gap = f"{(rnd['mean'] - mean if lower else mean - rnd['mean']):+.{digits}f}"
      lines.append(f"| {cell} | {pool} | {mean:.{digits}f} ± {std:.{digits}f} ({len(values)}) | {baseline} | {gap} |")
  return "\n".join(lines)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m benchmarks.readout", description=__doc__.split("\n\n")[0])
  ap.add_argument("--data", help="HPT store with the task splits")
  ap.add_argument("--backbone", help="exported backbone directory")
  ap.add_argument("--sensors", default="xela,tac02,dtact9,gsmini", help="comma-separated sensors to probe")
  ap.add_argument("--tasks", default="classification,force", help="comma-separated downstream tasks")
  ap.add_argument("--seeds", type=int, default=3, help="probe seeds 0..N-1 per feature set (mean ± std)")
  ap.add_argument("--random_inits", type=int, default=1,
                  help="initialisations (seeds 0..N-1) of the random-weight architecture for random/* sets")
  ap.add_argument("--probe", choices=("linear", "ridge"), default="linear",
                  help="linear: the project's validated linear probe; ridge: closed-form ridge, "
                       "lambda on the val fold (force only), to rule out the probe's optimiser")
  ap.add_argument("--target_r2", action="store_true",
                  help="also report, for every network feature set, the test R^2 of a ridge from it "
                       "to each summary-target part (what of the target it holds linearly)")
  ap.add_argument("--sets", default="", help="comma-separated feature sets to probe (default: all of them)")
  ap.add_argument("--out", default=None, help="also write the JSON here")
  ap.add_argument("--markdown", default=None, help="a readout JSON to print as a Markdown table (no run)")
  ap.add_argument("--compare", nargs="+", default=None, metavar="JSON",
                  help="readout JSONs of backbones from several pretraining seeds: print mean ± std over "
                       "them beside random weights (no run)")
  ap.add_argument("--random", nargs="+", default=[], metavar="JSON",
                  help="with --compare: readout JSONs whose random/* sets are the baseline (their "
                       "backbone/* sets are not read)")
  args = ap.parse_args(argv)
  if args.markdown:
    print(markdown(json.loads(open(args.markdown).read())))
    return 0
  if args.compare:
    print(compare([json.loads(open(p).read()) for p in args.compare],
                  [json.loads(open(p).read()) for p in args.random]))
    return 0
  res = run(args.data, args.backbone, args.sensors.split(","), args.tasks.split(","),
            list(range(args.seeds)), sets=[s for s in args.sets.split(",") if s],
            log=lambda s: print(s, file=sys.stderr, flush=True), random_inits=args.random_inits,
            probe=args.probe, target_r2=args.target_r2)
  print(json.dumps(res, indent=1))
  if args.out:
    write_json_atomic(args.out, res)
  return 0


if __name__ == "__main__":
  from experiments.runtime.allocator import use_tcmalloc

  use_tcmalloc()
  sys.exit(main())
