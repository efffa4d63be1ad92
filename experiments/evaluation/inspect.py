"""The shared latent space in a picture and numbers (`python -m experiments.inspect`).

For every pair (i, j) of the backbone, the paired windows of the store's classification test fold
(same window id: one synchronized window seen by both sensors) are embedded, and
  - OUT/embeddings.png shows a PCA of the pooled embeddings of every sensor together, coloured
    by sensor and by object;
  - cross-sensor retrieval scores each ordered pair i -> j: a window of sensor i picks its
    partner among a block of candidate windows of sensor j, by
      pooled:    cosine similarity of the pooled embeddings mean_n T(E(x))_n;
      predictor: the error of P_ij(h_i, z_v^j) against the candidate's own masked tokens h_j
                 (workdirs only: an exported backbone holds no predictors);
    each for the pretrained weights and for random weights of the same architecture (control).
Writes OUT/inspect.json and OUT/inspect.md.
"""

from __future__ import annotations

import dataclasses
import functools
import io
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.runtime import files
from htt_jax.backbone import Backbone, is_backbone, load_backbone
from htt_jax.encode import embed_preprocessed
from htt_jax.model import tokenizers
from htt_jax.model.htt import HTT, predictor_name

MAX_BLOCK = 64  # candidates per query: bounds the predictor's cost (query x candidate passes)
PAIR_BATCH = 512  # (query, candidate) pairs per jitted predictor call


@dataclasses.dataclass(frozen=True)
class Source:
  """What --backbone names: the backbone, and the predictors when it is a pretraining workdir."""

  path: Path
  kind: str  # "backbone" | "workdir"
  backbone: Backbone
  predictors: dict | None  # {'src->tgt': params} from the workdir's latest checkpoint


@dataclasses.dataclass(frozen=True)
class Retrieval:
  """Top-1 accuracy of picking the true partner among `candidates` windows (chance 1/candidates)."""

  top1: float
  candidates: int
  queries: int

  @property
  def chance(self) -> float:
    return 1.0 / self.candidates


def load_source(path) -> Source:
  """An exported backbone directory, or a pretraining workdir (backbone/ + predictors).

  Raises FileNotFoundError / ValueError naming `path` when it is neither.
  """
  from experiments.training import checkpointing, trainer
  from experiments.training.model_summary import build_model

  path = Path(path).expanduser().resolve()
  if not path.is_dir():
    raise FileNotFoundError(f"{path}: no such directory (--backbone is a backbone or a workdir)")
  if is_backbone(path):
    return Source(path, "backbone", load_backbone(path), None)
  if not ((path / "checkpoints").is_dir() and (path / "config.json").is_file()):
    raise ValueError(f"{path}: neither an exported backbone (backbone.json) nor a pretraining "
                     f"workdir (checkpoints/ and config.json)")
  if not is_backbone(path / "backbone"):
    raise FileNotFoundError(f"{path / 'backbone'}: the workdir has no exported backbone (run "
                            f"python -m experiments.export --workdir {path})")
  bb = load_backbone(path / "backbone")
  cfg = trainer.read_workdir_config(path)
  model = build_model(cfg)
  if model != bb.model:
    raise ValueError(f"{path}: config.json and backbone/backbone.json describe different models")
  one_device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=one_device),
                          jax.eval_shape(lambda: model.init(jax.random.key(0)))["predictors"])
  found, _ = checkpointing.restore_params(path, {"predictors": abstract}, where=str(path))
  if "predictors" not in found:
    raise ValueError(f"{path}: the latest checkpoint holds no predictors")
  return Source(path, "workdir", bb, found["predictors"])


# --- data ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PairData:
  """Paired windows of one pair: x[sensor] [n, *window] model-ready, object ids [n], window ids [n]."""

  sensors: tuple[str, str]
  x: dict
  object_ids: np.ndarray
  window_ids: np.ndarray


def read_pairs(data_dir, bb: Backbone, max_windows: int, seed: int) -> list[PairData]:
  """Up to `max_windows` windows per pair of the classification test fold, chosen with `seed`."""
  from data_pipelines.store import hpt_store
  from experiments.evaluation.probe.data import read_fold

  store = hpt_store.open_dataset(data_dir)
  folds = {}
  for sensor in sorted({s for p in bb.model.pairs for s in p}):
    if sensor not in store.sensor_specs:
      raise ValueError(f"{store.path}: the store has no sensor {sensor!r} (it has {store.sensor_names})")
    folds[sensor] = read_fold(store.path, "classification", sensor, "test",
                              image_size=bb.model.config.image_size, norm_stats=bb.norm_stats[sensor])
  rng = np.random.default_rng(seed)
  out = []
  for a, b in bb.model.pairs:
    common = np.intersect1d(folds[a].window_ids, folds[b].window_ids)
    if len(common) < 2:
      raise ValueError(f"{store.path}: the classification test fold has {len(common)} windows with "
                       f"both {a} and {b}; retrieval needs at least 2")
    chosen = np.sort(rng.choice(common, size=min(max_windows, len(common)), replace=False))
    unpaired = [int(w) for w in chosen if not {a, b} <= set(store.window_sensors(int(w)))]
    if unpaired:
      raise ValueError(f"{store.path}: windows {unpaired[:5]} do not carry both {a} and {b}")
    rows = {s: np.searchsorted(folds[s].window_ids, chosen) for s in (a, b)}
    y = folds[a].y[rows[a]]
    if not np.array_equal(y, folds[b].y[rows[b]]):
      raise ValueError(f"{store.path}: paired windows of {a} and {b} carry different object ids")
    out.append(PairData((a, b), {s: folds[s].x[rows[s]] for s in (a, b)}, y, chosen))
  return out


# --- retrieval ----------------------------------------------------------------------------------
def blocks(n: int, seed: int, max_block: int = MAX_BLOCK) -> np.ndarray:
  """[num_blocks, size] window indices: a seeded shuffle of 0..n-1 cut into equal blocks of at
  most `max_block` (the last n mod num_blocks windows are left out)."""
  num = -(-n // max_block)
  size = n // num
  return np.random.default_rng(seed).permutation(n)[:num * size].reshape(num, size)


def top1(scores_QxC: np.ndarray) -> np.ndarray:
  """[Q] bool: query q's best-scoring candidate is candidate q (its partner); higher is better."""
  return np.argmax(scores_QxC, axis=1) == np.arange(len(scores_QxC))


def cosine_scores(query_QxD: np.ndarray, cand_CxD: np.ndarray) -> np.ndarray:
  q = query_QxD / np.maximum(np.linalg.norm(query_QxD, axis=1, keepdims=True), 1e-12)
  c = cand_CxD / np.maximum(np.linalg.norm(cand_CxD, axis=1, keepdims=True), 1e-12)
  return q @ c.T


def retrieve(score_block, n: int, seed: int, max_block: int = MAX_BLOCK) -> Retrieval:
  """Top-1 over blocks: `score_block(ids [B]) -> [B, B]` scores of queries ids vs candidates ids."""
  ids = blocks(n, seed, max_block)
  hits = np.concatenate([top1(np.asarray(score_block(block))) for block in ids])
  return Retrieval(float(hits.mean()), ids.shape[1], int(hits.size))


def pooled_retrieval(query_NxD, partner_NxD, *, seed: int = 0, max_block: int = MAX_BLOCK) -> Retrieval:
  """Row k of `partner_NxD` is the partner of query k; candidates ranked by cosine similarity."""
  query_NxD, partner_NxD = np.asarray(query_NxD, np.float32), np.asarray(partner_NxD, np.float32)
  return retrieve(lambda b: cosine_scores(query_NxD[b], partner_NxD[b]), len(query_NxD), seed, max_block)


@functools.lru_cache(maxsize=16)
def _visible_fn(model: HTT, tgt: str):
  """jit(params, x [C, *window], keep [1, K]) -> z_v^j [C, K, D] = T(E_j(x on the kept tokens))."""

  def fn(params, x, keep_1xK):
    patches = tokenizers.patchify(model.spec(tgt), x)
    keep = jnp.broadcast_to(keep_1xK, (x.shape[0], keep_1xK.shape[1]))
    tokens = model.encode_tokens(params, tgt, tokenizers.gather_tokens(patches, keep), keep)
    return model.trunk(params, tokens).astype(jnp.float32)

  return jax.jit(fn)


@functools.lru_cache(maxsize=16)
def _error_fn(model: HTT, src: str, tgt: str):
  """jit(params, h_src [Q, S, D], z_v [C, K, D], target [C, M, D], keep, mask) -> [Q, C]: mean
  squared error of P_ij(h_src[q], z_v[c]) against target[c]."""

  def fn(params, h_QxSxD, z_CxKxD, target_CxMxD, keep_1xK, mask_1xM):
    q, c = h_QxSxD.shape[0], z_CxKxD.shape[0]
    source = jnp.repeat(h_QxSxD, c, axis=0)  # row q * C + c pairs query q with candidate c
    z = jnp.tile(z_CxKxD, (q, 1, 1))
    keep = jnp.broadcast_to(keep_1xK, (q * c, keep_1xK.shape[1]))
    mask = jnp.broadcast_to(mask_1xM, (q * c, mask_1xM.shape[1]))
    pred = model.predict(params, src, tgt, source, z, keep, mask).astype(jnp.float32)
    pred = pred.reshape((q, c) + pred.shape[1:])
    return jnp.mean(jnp.square(pred - target_CxMxD[None]), axis=(2, 3))

  return jax.jit(fn)


def _in_chunks(fn, x: np.ndarray, size: int) -> np.ndarray:
  """fn over x in chunks of `size` rows, the last one padded (one compiled shape)."""
  out = []
  for i in range(0, len(x), size):
    chunk = x[i:i + size]
    pad = size - len(chunk)
    if pad:
      chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
    out.append(np.asarray(fn(chunk))[:size - pad])
  return np.concatenate(out)


def masked_targets(model: HTT, params, tgt: str, x_tgt, h_tgt_NxTxD, mask_rng):
  """The candidates' side of P_ij with one fixed mask (target_mask_ratio), as in the step:
  (z_v^j [N, K, D] = T(E_j(kept patches)), h_j at the masked tokens [N, M, D], keep [1, K],
  mask [1, M])."""
  spec = model.spec(tgt)
  keep, mask = tokenizers.random_masking(mask_rng, 1, model.num_tokens(tgt), spec.target_mask_ratio)
  visible = _visible_fn(model, tgt)
  z_v = _in_chunks(lambda x: visible(params, x, keep), np.asarray(x_tgt, np.float32), 64)
  return z_v, np.take(np.asarray(h_tgt_NxTxD), np.asarray(mask[0]), axis=1), keep, mask


def predictor_errors(model: HTT, params, src: str, tgt: str, h_src_QxSxD, z_v_CxKxD, target_CxMxD,
                     keep_1xK, mask_1xM) -> np.ndarray:
  """[Q, C] mean squared error of P_ij(h_i of query q, z_v^j of candidate c) against candidate
  c's masked tokens: the alignment loss (eq. 2) of the pair (q, c)."""
  error = _error_fn(model, src, tgt)
  fn = lambda h: error(params, h, z_v_CxKxD, target_CxMxD, keep_1xK, mask_1xM)
  return _in_chunks(fn, np.asarray(h_src_QxSxD), max(1, PAIR_BATCH // len(z_v_CxKxD)))


def predictor_retrieval(model: HTT, params, src: str, tgt: str, h_src_NxSxD, x_tgt, h_tgt_NxTxD,
                        mask_rng, *, seed: int = 0, max_block: int = MAX_BLOCK) -> Retrieval:
  """Row k of the target arrays is the partner of source window k; the candidate with the
  lowest `predictor_errors` is retrieved."""
  z_v, target, keep, mask = masked_targets(model, params, tgt, x_tgt, h_tgt_NxTxD, mask_rng)
  score_block = lambda ids: -predictor_errors(model, params, src, tgt, h_src_NxSxD[ids], z_v[ids],
                                              target[ids], keep, mask)
  return retrieve(score_block, len(x_tgt), seed, max_block)


def evaluate(model: HTT, params, pairs: list[PairData], *, with_predictor: bool, seed: int):
  """{'i->j': {pooled_top1, predictor_top1, chance, candidates, queries}}, and the pooled
  embeddings {(pair index, sensor): [n, D]}."""
  results, pooled = {}, {}
  for p, pair in enumerate(pairs):
    tokens = {}
    for s in pair.sensors:
      if with_predictor:  # one pass gives both: the pooled embedding is the mean over tokens
        tokens[s] = embed_preprocessed(model, params, s, pair.x[s], pool=False)
        pooled[p, s] = tokens[s].mean(axis=1)
      else:
        pooled[p, s] = embed_preprocessed(model, params, s, pair.x[s], pool=True)
    a, b = pair.sensors
    for k, (src, tgt) in enumerate(((a, b), (b, a))):
      pooled_r = pooled_retrieval(pooled[p, src], pooled[p, tgt], seed=seed)
      row = {"pooled_top1": pooled_r.top1, "predictor_top1": None, "chance": pooled_r.chance,
             "candidates": pooled_r.candidates, "queries": pooled_r.queries}
      if with_predictor:
        mask_rng = jax.random.fold_in(jax.random.key(seed), 2 * p + k)
        pred_r = predictor_retrieval(model, params, src, tgt, tokens[src], pair.x[tgt], tokens[tgt],
                                     mask_rng, seed=seed)
        row["predictor_top1"] = pred_r.top1
      results[predictor_name(src, tgt)] = row
  return results, pooled


# --- picture and report -------------------------------------------------------------------------
def pca_2d(z_NxD: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(projection [N, 2] on the first two principal axes, their explained-variance fractions [2])."""
  z = np.asarray(z_NxD, np.float64)
  z = z - z.mean(axis=0)
  _, s, vt = np.linalg.svd(z, full_matrices=False)
  var = s ** 2
  frac = var[:2] / max(var.sum(), 1e-30)
  proj = z @ vt[:2].T
  if proj.shape[1] < 2:
    proj, frac = np.pad(proj, ((0, 0), (0, 2 - proj.shape[1]))), np.pad(frac, (0, 2 - len(frac)))
  return proj.astype(np.float32), frac


def embeddings_png(z_NxD, sensors, object_ids, title: str) -> tuple[bytes, list[float]]:
  """Two PCA panels of the pooled embeddings, coloured by sensor and by object id; PNG bytes."""
  from matplotlib.figure import Figure  # object API: no pyplot state, no display

  proj, frac = pca_2d(z_NxD)
  sensors, object_ids = np.asarray(sensors), np.asarray(object_ids)
  fig = Figure(figsize=(11, 4.8))
  ax_s, ax_o = fig.subplots(1, 2)
  for k, s in enumerate(sorted(set(sensors.tolist()))):
    m = sensors == s
    ax_s.scatter(proj[m, 0], proj[m, 1], s=9, alpha=0.7, color=f"C{k % 10}", label=s)
  ax_s.legend(fontsize=8, markerscale=1.5)
  ax_s.set_title("(a) by sensor", fontsize=10)
  im = ax_o.scatter(proj[:, 0], proj[:, 1], s=9, alpha=0.7, c=object_ids,
                    cmap="tab20" if object_ids.max(initial=0) < 20 else "viridis")
  fig.colorbar(im, ax=ax_o, label="object id")
  ax_o.set_title("(b) by object", fontsize=10)
  for ax in (ax_s, ax_o):
    ax.set_xlabel(f"PC1 ({100 * frac[0]:.1f}% of variance)")
    ax.set_ylabel(f"PC2 ({100 * frac[1]:.1f}%)")
  fig.suptitle(title, fontsize=10)
  fig.tight_layout()
  buf = io.BytesIO()
  fig.savefig(buf, format="png", dpi=110)
  return buf.getvalue(), [float(f) for f in frac]


def markdown(result: dict) -> str:
  """The retrieval table of an inspect.json."""
  fmt = lambda v: "-" if v is None else f"{v:.3f}"
  lines = ["| pair | weights | pooled top-1 | predictor top-1 | chance | candidates | queries |",
           "|---|---|---|---|---|---|---|"]
  for weights in ("backbone", "random"):
    for name, r in result[weights].items():
      lines.append(f"| {name} | {weights} | {fmt(r['pooled_top1'])} | {fmt(r['predictor_top1'])} | "
                   f"{r['chance']:.3f} | {r['candidates']} | {r['queries']} |")
  if result["predictor_note"]:
    lines.append(f"\n{result['predictor_note']}")
  return "\n".join(lines) + "\n"


def run_inspect(backbone, data_dir, out_dir, *, windows: int = 256, seed: int = 0, log=print) -> dict:
  """`python -m experiments.inspect`: writes OUT/embeddings.png, OUT/inspect.json, OUT/inspect.md."""
  from data_pipelines.store import hpt_store

  store = hpt_store.open_dataset(data_dir)  # a folder that is not a store fails here, first
  source = load_source(backbone)
  bb, model = source.backbone, source.backbone.model
  log(f"reading paired classification test windows of {[list(p) for p in model.pairs]} from {store.path}")
  pairs = read_pairs(store.path, bb, windows, seed)
  with_predictor = source.predictors is not None
  note = None if with_predictor else (
      f"predictor retrieval skipped: {source.path} is an exported backbone (encoders + trunk "
      f"only); pass the pretraining workdir to score the predictors")
  trained = dict(bb.params, **({"predictors": source.predictors} if with_predictor else {}))
  # jitted: an eager init of the tiny model takes ~18 s of CPU, one op at a time
  random = jax.jit(lambda rng: model.init(rng, with_heads=with_predictor))(jax.random.key(seed))
  random = {k: random[k] for k in trained}  # the same tree: the jitted functions compile once
  result = {"inputs": {"backbone": str(source.path), "source": source.kind, "data": str(store.path),
                       "split": "classification", "fold": "test", "windows": windows, "seed": seed,
                       "paired_windows": {"+".join(p.sensors): len(p.window_ids) for p in pairs}},
            "predictor_note": note}
  for weights, params in (("backbone", trained), ("random", random)):
    log(f"retrieval with the {weights} weights")
    result[weights], pooled = evaluate(model, params, pairs, with_predictor=with_predictor, seed=seed)
    if weights == "backbone":
      keys = list(pooled)
      png, frac = embeddings_png(np.concatenate([pooled[k] for k in keys]),
                                 np.concatenate([[s] * len(pooled[p, s]) for p, s in keys]),
                                 np.concatenate([pairs[p].object_ids for p, _ in keys]),
                                 f"pooled embeddings, all sensors together: {source.kind} {source.path}")
      result["pca_explained_variance"] = frac
  out_dir = Path(out_dir)
  files.write_bytes_atomic(out_dir / "embeddings.png", png)
  files.write_json_atomic(out_dir / "inspect.json", result)
  table = markdown(result)
  files.write_text_atomic(out_dir / "inspect.md", table)
  log(table)
  return result
