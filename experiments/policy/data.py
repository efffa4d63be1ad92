"""What the policy sees: observation features per condition, tactile embeddings, training chunks.

Conditions (`--obs`):
  qpos    the gripper's joint state only
  wrench  qpos + each fingertip's 6-D wrench
  htt     qpos + each fingertip's tactile window embedded by a frozen pretrained backbone
  random  qpos + the same architecture's embeddings at random initialisation (one fixed seed):
          the control that separates "the backbone" from "more inputs"
Embeddings are the trunk's tokens of each fingertip's window, reduced by `EMBEDDINGS`:
  tokens   all of them, [N_f, D] (optical: 2 tubelets x rows x cols; taxel: time patches)
  spatial  their mean over the window's time axis, one token per position on the sensor (optical:
           rows x cols, so where on the gel the contact is stays visible to the policy; taxel: one
           token, its taxels live in the channels of every token), ~half the tokens
  pooled   their mean, one token per fingertip (what `htt_jax.encode(pool=True)` returns)
They are computed once per demonstration frame before training and batched over all environments
in rollouts, with the preprocessing of pretraining (`htt_jax.preprocess.preprocess_window`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from experiments.runtime.console import UsageError
from htt_jax import sensors as sensor_registry
from htt_jax.backbone import Backbone, load_backbone
from htt_jax.encode import check_window, embed_preprocessed
from htt_jax.model.htt import HTT
from htt_jax.model.tokenizers import token_grid
from htt_jax.preprocess import preprocess_window

CONDITIONS = ("qpos", "wrench", "htt", "random")
EMBEDDING_CONDITIONS = ("htt", "random")
EMBEDDINGS = ("tokens", "spatial", "pooled")


class PolicyError(UsageError):
  """A problem with what a policy run was asked for (task, condition, backbone, sensors)."""


def parse_conditions(text: str) -> tuple[str, ...]:
  conditions = tuple(c.strip() for c in text.split(",") if c.strip())
  unknown = [c for c in conditions if c not in CONDITIONS]
  if unknown or not conditions:
    raise PolicyError(f"unknown observation condition(s) {unknown or [text]}; choose from {list(CONDITIONS)}")
  if len(set(conditions)) != len(conditions):
    raise PolicyError(f"--obs names a condition twice: {text!r}")
  return conditions


def parse_encoder_for(items) -> dict[str, str]:
  """["gelsight=gsmini", ...] -> {"gelsight": "gsmini"}: a fingertip sensor embedded zero-shot by
  another sensor's encoder."""
  out = {}
  for item in items or ():
    sensor, sep, via = item.partition("=")
    if not sep or not sensor.strip() or not via.strip():
      raise PolicyError(f"--encoder_for takes SENSOR=ENCODER (e.g. gelsight=gsmini), got {item!r}")
    out[sensor.strip()] = via.strip()
  return out


@dataclasses.dataclass(frozen=True)
class Embedder:
  """Embeds raw fingertip windows: one frozen model, one encoder per fingertip.

  Attributes:
    model, params: an encoder per fingertip sensor + the trunk.
    norm_stats: {sensor: (mean [C], std [C])} the windows are normalised with.
    fingertips: the environment's fingertip sensors, in observation order; each has its encoder
      in `params` (a --encoder_for sensor: a copy of its source's encoder, zero-shot).
    reduce: which tokens reach the policy (`EMBEDDINGS`).
    source: where the weights come from (for reports).
  """

  model: HTT
  params: dict
  norm_stats: dict
  fingertips: tuple[str, ...]
  reduce: str
  source: str

  def __post_init__(self):
    if self.reduce not in EMBEDDINGS:
      raise PolicyError(f"unknown embedding reduction {self.reduce!r}; choose from {list(EMBEDDINGS)}")

  def _reduce(self, sensor: str, z_NxTxD: np.ndarray) -> np.ndarray:
    if self.reduce == "pooled":
      return z_NxTxD.mean(axis=1, keepdims=True)
    if self.reduce == "spatial":
      grid = token_grid(self.model.spec(sensor), self.model.config.image_size)
      z = z_NxTxD.reshape((len(z_NxTxD),) + grid + z_NxTxD.shape[-1:]).mean(axis=1)
      return z.reshape(len(z_NxTxD), -1, z_NxTxD.shape[-1])
    return z_NxTxD

  def embed(self, windows, references, batch_size: int = 64) -> tuple[np.ndarray, ...]:
    """windows: one raw window batch [n, *window] per fingertip; references: one non-contact frame
    per fingertip, [*frame] (shared) or [n, *frame]. Returns one float32 [n, N_f, D] per fingertip."""
    out = []
    image_size = self.model.config.image_size
    for sensor, window, reference in zip(self.fingertips, windows, references, strict=True):
      spec = self.model.spec(sensor)
      window, reference = np.asarray(window), np.asarray(reference)
      check_window(spec, window, image_size)
      if reference.ndim == window.ndim - 2:
        reference = np.broadcast_to(reference, (len(window),) + reference.shape)
      mean, std = self.norm_stats[sensor]
      x = np.stack([preprocess_window(spec, w, r, mean, std, image_size) for w, r in zip(window, reference)])
      out.append(self._reduce(sensor, embed_preprocessed(self.model, self.params, sensor, x, pool=False,
                                                         batch_size=batch_size)))
    return tuple(out)


def _with_zero_shot(backbone: Backbone, fingertips, encoder_for: dict, where: str) -> Backbone:
  from experiments.evaluation.adapt import zero_shot

  for sensor, via in encoder_for.items():
    if sensor not in fingertips:
      raise PolicyError(f"--encoder_for {sensor}={via}: {sensor!r} is not a fingertip sensor of this run "
                        f"({list(fingertips)})")
    if via not in backbone.params["encoders"]:
      raise PolicyError(f"--encoder_for {sensor}={via}: backbone {where} has no encoder for {via!r}; it has "
                        f"{sorted(backbone.params['encoders'])}")
    try:
      backbone = zero_shot(backbone, sensor_registry.get(sensor), via)
    except (KeyError, ValueError) as e:
      raise PolicyError(f"--encoder_for {sensor}={via}: {e}") from e
  return backbone


def make_embedder(condition: str, backbone: Backbone | str | Path | None, fingertips, *,
                  encoder_for: dict | None = None, reduce: str = "spatial", random_seed: int = 0,
                  backbone_dir: str | None = None) -> Embedder:
  """The embedder of an embedding condition ("htt": the backbone's weights; "random": the same
  architecture initialised from `random_seed`, with the backbone's normalisation statistics).

  backbone: a loaded backbone (then `backbone_dir` names it in messages) or its directory.
  Raises PolicyError naming the sensor and the backbone directory when a fingertip's sensor has
  no encoder in the backbone (and no --encoder_for).
  """
  if condition not in EMBEDDING_CONDITIONS:
    raise ValueError(f"condition {condition!r} has no embeddings")
  if backbone is None:
    raise PolicyError(f"--obs {condition} needs --backbone (an exported backbone directory)")
  where = backbone_dir or (str(backbone) if not isinstance(backbone, Backbone) else "(a loaded backbone)")
  if not isinstance(backbone, Backbone):
    try:
      backbone = load_backbone(backbone)
    except (FileNotFoundError, ValueError) as e:  # no backbone.json / another format
      raise PolicyError(f"--backbone: {e}") from e
  fingertips = tuple(fingertips)
  backbone = _with_zero_shot(backbone, fingertips, dict(encoder_for or {}), where)
  for sensor in fingertips:
    if sensor not in backbone.params["encoders"] or sensor not in backbone.norm_stats:
      optical = sorted((s for s in backbone.params["encoders"] if backbone.model.spec(s).is_optical),
                       key=lambda s: s != "gsmini")  # GelSight Mini first: Taxim renders both it and GelSight
      hint = (f", or embed it zero-shot with another optical sensor's encoder: --encoder_for {sensor}={optical[0]}"
              if sensor_registry.get(sensor).is_optical and optical else "")
      raise PolicyError(f"backbone {where} has no encoder for the fingertip sensor {sensor!r} (it has "
                        f"{sorted(backbone.params['encoders'])}); adapt one with `python -m experiments.adapt "
                        f"--sensor {sensor}` and pass the adapted backbone{hint}")
  sensors = tuple(dict.fromkeys(fingertips))
  norm_stats = {s: backbone.norm_stats[s] for s in sensors}
  model = HTT(backbone.model.config, tuple(backbone.model.spec(s) for s in sensors), ())
  if condition == "htt":
    params = {"encoders": {s: backbone.params["encoders"][s] for s in sensors}, "trunk": backbone.params["trunk"]}
    source = where + "".join(f" ({s}: zero-shot encoder of {v})" for s, v in (encoder_for or {}).items())
  else:
    from experiments.evaluation.probe.run import scratch_params  # the probes' random init (Scratch)

    params = scratch_params(model, random_seed)
    source = f"random init (seed {random_seed}) of {where}'s architecture"
  return Embedder(model=model, params=params, norm_stats=norm_stats, fingertips=fingertips,
                  reduce=reduce, source=source)


def observation_features(obs: dict, condition: str, embedder: Embedder | None = None) -> dict:
  """Raw (unnormalised) features of a batch of observations [n, ...] for `condition`."""
  features = {"qpos": np.asarray(obs["qpos"], np.float32)}
  if condition == "wrench":
    features["wrench"] = np.asarray(obs["wrench"], np.float32)
  elif condition in EMBEDDING_CONDITIONS:
    if embedder is None:
      raise ValueError(f"condition {condition!r} needs an embedder")
    features["tactile"] = embedder.embed(obs["tactile"], obs["reference"])
  return features


@dataclasses.dataclass(frozen=True)
class Normalizer:
  """Per-feature standardisation fitted on the demonstrations: qpos and wrench per dimension,
  tactile embeddings per fingertip and channel (over frames and tokens), so the pretrained and the
  random embeddings reach the policy at the same scale."""

  stats: dict  # the features' tree with (mean, std) leaves

  @classmethod
  def fit(cls, features: dict) -> "Normalizer":
    def fit_one(x, axes):
      mean, std = x.mean(axis=axes), x.std(axis=axes)
      return mean.astype(np.float32), np.maximum(std, 1e-3 * std.max() + 1e-6).astype(np.float32)

    stats = {"qpos": fit_one(features["qpos"], 0)}
    if "wrench" in features:
      stats["wrench"] = fit_one(features["wrench"], 0)
    if "tactile" in features:
      stats["tactile"] = tuple(fit_one(t, (0, 1)) for t in features["tactile"])
    return cls(stats)

  def __call__(self, features: dict) -> dict:
    out = {}
    for key, value in features.items():
      if key == "tactile":
        out[key] = tuple(((t - m) / s).astype(np.float32) for t, (m, s) in zip(value, self.stats[key]))
      else:
        m, s = self.stats[key]
        out[key] = ((value - m) / s).astype(np.float32)
    return out


def action_chunks(actions_TxA, chunk: int) -> tuple[np.ndarray, np.ndarray]:
  """Targets [T, K, A] (a[t + k], zero past the end) and their mask [T, K] (t + k < T)."""
  actions_TxA = np.asarray(actions_TxA, np.float32)
  t_len, a_dim = actions_TxA.shape
  padded = np.concatenate([actions_TxA, np.zeros((chunk, a_dim), np.float32)])
  idx_TxK = np.arange(t_len)[:, None] + np.arange(chunk)[None, :]
  return padded[idx_TxK], idx_TxK < t_len


@dataclasses.dataclass(frozen=True)
class DemoSet:
  """Training examples: every frame of every demonstration.

  Attributes:
    features: normalised features, leading axis N (all frames of all demonstrations).
    targets_NxKxA, mask_NxK: the next K actions from each frame and which are real (not padding).
    episode_N: which demonstration each frame comes from.
    normalizer: what normalised `features` (applied again to rollout observations).
  """

  features: dict
  targets_NxKxA: np.ndarray
  mask_NxK: np.ndarray
  episode_N: np.ndarray
  normalizer: Normalizer

  def __len__(self) -> int:
    return len(self.targets_NxKxA)


def demo_observations(demos) -> dict:
  """All frames of all demonstrations as one observation batch (each frame with its demonstration's
  reference), so embeddings run in full batches."""
  frames = sum(len(d["actions"]) for d in demos)
  refs = []
  for f in range(len(demos[0]["tactile"])):
    ref = np.empty((frames,) + np.shape(demos[0]["reference"][f]), np.asarray(demos[0]["reference"][f]).dtype)
    start = 0
    for d in demos:
      ref[start:start + len(d["actions"])] = d["reference"][f]
      start += len(d["actions"])
    refs.append(ref)
  return {"qpos": np.concatenate([d["qpos"] for d in demos]), "wrench": np.concatenate([d["wrench"] for d in demos]),
          "tactile": tuple(np.concatenate([d["tactile"][f] for d in demos]) for f in range(len(refs))),
          "reference": tuple(refs)}


def demo_set(demos, condition: str, chunk: int, embedder: Embedder | None = None) -> DemoSet:
  """Features (embeddings computed once per frame), chunk targets and the fitted normaliser."""
  if not demos:
    raise PolicyError("no demonstrations to train on")
  obs = demo_observations(demos) if condition in EMBEDDING_CONDITIONS else {
      "qpos": np.concatenate([d["qpos"] for d in demos]), "wrench": np.concatenate([d["wrench"] for d in demos])}
  features = observation_features(obs, condition, embedder)
  chunks = [action_chunks(d["actions"], chunk) for d in demos]
  normalizer = Normalizer.fit(features)
  return DemoSet(features=normalizer(features),
                 targets_NxKxA=np.concatenate([c[0] for c in chunks]),
                 mask_NxK=np.concatenate([c[1] for c in chunks]),
                 episode_N=np.concatenate([np.full(len(d["actions"]), i) for i, d in enumerate(demos)]),
                 normalizer=normalizer)
