"""Pictures a person can open: MAE reconstructions per sensor, and loss curves."""

from __future__ import annotations

import concurrent.futures
import io
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from experiments.runtime.files import write_bytes_atomic
from htt_jax.model import tokenizers
from htt_jax.model.htt import HTT
from htt_jax.pretraining.train_step import MaeSettings, mae_masks


def reconstruct(model: HTT, params, sensor: str, x, rng, settings: MaeSettings = MaeSettings()):
  """(input, masked input, reconstruction) for a model-ready batch of one sensor, masked as in
  training (`settings`).

  Norm-pix predictions are mapped back with each true patch's mean and standard deviation, as in
  MAE's visualisations; raw-target predictions are shown as they are, like the visible patches.
  """
  spec = model.spec(sensor)
  patches = tokenizers.patchify(spec, x)
  b = patches.shape[0]
  keep, mask = mae_masks(model, sensor, rng, b, settings)
  z = model.trunk(params, model.encode_tokens(params, sensor, tokenizers.gather_tokens(patches, keep), keep))
  pred = model.decode(params, sensor, z, keep, mask)
  if settings.norm_pix(spec):
    true_masked = tokenizers.gather_tokens(patches, mask)
    mean = true_masked.mean(-1, keepdims=True)
    pred = pred * jnp.sqrt(true_masked.var(-1, keepdims=True) + 1e-6) + mean
  rows = jnp.arange(b)[:, None]
  recon = patches.at[rows, mask].set(pred)
  masked = patches.at[rows, mask].set(0.0)
  shape = x.shape[1:]
  return x, tokenizers.unpatchify(spec, masked, shape), tokenizers.unpatchify(spec, recon, shape)


def _pyplot():
  import matplotlib
  matplotlib.use("Agg")  # files only, no display
  import matplotlib.pyplot as plt
  return plt


_TILE, _GAP = 96, 4  # pixels per panel of the reconstruction mosaic, and between panels


def _panel(window, optical: bool, scale: float | None) -> np.ndarray:
  """One [_TILE, _TILE, 3] RGB panel: an optical window's last frame (1-99 % percentile range),
  or a taxel window as channels (rows) x time (columns) on a diverging map of +-scale (taxel
  windows only)."""
  if optical:
    frame = window[-1]
    lo, hi = np.percentile(frame, [1, 99])
    rgb = np.clip((frame - lo) / max(hi - lo, 1e-6), 0, 1)
  else:
    from matplotlib import colormaps
    rgb = colormaps["coolwarm"](np.clip(0.5 + 0.5 * window.T / scale, 0, 1))[..., :3]
  return cv2.resize(rgb.astype(np.float32), (_TILE, _TILE), interpolation=cv2.INTER_NEAREST)


def save_reconstructions(path, model: HTT, results: dict, step: int, samples: int = 2) -> Path:
  """results: sensor -> (input, masked, reconstruction) batches. One row per sensor sample.

  The panels are composed into one image and drawn as a single matplotlib image (object API
  only, no pyplot state, so any one thread may call it): ~0.1 CPU-s a figure, against 0.6-1.5
  for one subplot per panel. The file is written to a temporary name and renamed.
  """
  from matplotlib.figure import Figure
  rows = [(s, i) for s in results for i in range(min(samples, results[s][0].shape[0]))]
  pitch = _TILE + _GAP
  mosaic = np.ones((len(rows) * pitch - _GAP, 3 * pitch - _GAP, 3), np.float32)
  labels = []
  for r, (sensor, i) in enumerate(rows):
    optical = model.spec(sensor).is_optical
    windows = [np.asarray(arr[i]) for arr in results[sensor]]
    # The input's range, for all three panels of a taxel row.
    scale = None if optical else max(float(np.abs(windows[0]).max()), 1e-6)
    for c, window in enumerate(windows):
      mosaic[r * pitch:r * pitch + _TILE, c * pitch:c * pitch + _TILE] = _panel(window, optical, scale)
    labels.append(f"{sensor} #{i}\n" + ("last frame" if optical else "channels x time →"))
  dpi, left, top = 80, 1.5, 0.6  # margins in inches: row labels, column labels and title
  w, h = mosaic.shape[1] / dpi, mosaic.shape[0] / dpi
  fig = Figure(figsize=(w + left + 0.1, h + top + 0.05), dpi=dpi)
  ax = fig.add_axes((left / (w + left + 0.1), 0.05 / (h + top + 0.05),
                     w / (w + left + 0.1), h / (h + top + 0.05)))
  ax.imshow(mosaic, interpolation="nearest")
  ax.set_xticks([c * pitch + _TILE / 2 for c in range(3)], ["input", "masked", "reconstruction"],
                fontsize=9)
  ax.xaxis.tick_top()
  ax.set_yticks([r * pitch + _TILE / 2 for r in range(len(rows))], labels, fontsize=8)
  ax.tick_params(length=0)
  for spine in ax.spines.values():
    spine.set_visible(False)
  fig.suptitle(f"MAE reconstructions at step {step}", y=1 - 0.1 / (h + top + 0.05), fontsize=10)
  png = io.BytesIO()
  fig.savefig(png, format="png")
  return write_bytes_atomic(path, png.getvalue())


def save_loss_curves(path, records: list[dict]) -> Path | None:
  """Loss curves from metrics.jsonl records: MAE per sensor, alignment per pair, alpha."""
  if not records:
    return None
  plt = _pyplot()
  steps = [r["step"] for r in records]
  fig, axes = plt.subplots(1, 3, figsize=(15, 4))
  for key in sorted(records[-1]):
    series = [r.get(key, np.nan) for r in records]
    if key.startswith("mae/"):
      axes[0].plot(steps, series, label=key[4:])
    elif key.startswith("align/"):
      axes[1].plot(steps, series, label=key[6:])
  axes[2].plot(steps, [r["alpha"] for r in records], label="alpha")
  axes[2].plot(steps, [r["lr"] * 1e3 for r in records], label="lr x 1e3")
  for ax, title in zip(axes, ("MAE loss per sensor", "alignment loss per ordered pair", "schedules")):
    ax.set_title(title)
    ax.set_xlabel("step")
    ax.legend(fontsize=8)
  axes[0].set_yscale("log")
  fig.tight_layout()
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path


def reconstruct_fn(model: HTT, settings: MaeSettings = MaeSettings()):
  """A jitted `(params, sensor_batches, rng) -> {sensor: (input, masked, recon)}`."""
  def fn(params, x_by_sensor, rng):
    return {s: reconstruct(model, params, s, x, jax.random.fold_in(rng, i), settings)
            for i, (s, x) in enumerate(sorted(x_by_sensor.items()))}
  return jax.jit(fn)


class TrainingReconstructions:
  """The trainer's reconstruction figures of the first `samples` windows of each sensor.

  One background thread does the slow parts in order: first it compiles the jitted function
  (ahead of time, from the moment this is made, while the train step compiles), so the first
  figure does not stall the training loop for a compilation; then it draws each figure while
  training goes on (one at a time; `close` waits for the last). Inputs are replicated, so any
  mesh works.
  """

  def __init__(self, model: HTT, abstract_params, replicated, samples: int = 2,
               settings: MaeSettings = MaeSettings()):
    self.model, self.samples, self.replicated = model, samples, replicated
    sensors = [s for pair in model.pairs for s in pair]
    x = {s: jax.ShapeDtypeStruct((samples,) + model.window_shape(s), jnp.float32, sharding=replicated)
         for s in sensors}
    key = jax.eval_shape(lambda: jax.random.key(0))
    key = jax.ShapeDtypeStruct(key.shape, key.dtype, sharding=replicated)
    self._worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="figures")
    self._compiled = self._worker.submit(
        lambda: reconstruct_fn(model, settings).lower(abstract_params, x, key).compile())
    self._drawn: concurrent.futures.Future | None = None

  def save(self, path, params, x_by_sensor: dict, rng, step: int) -> None:
    """Dispatches the reconstruction of `x_by_sensor` ({sensor: host array [b, ...]}) with
    `params` and returns: the background thread fetches it and draws the figure to `path`
    (after the previous figure is done). The caller may donate `params` to its next step at
    once: a donating computation waits for the reads already dispatched."""
    x = {s: jax.device_put(np.asarray(v[:self.samples]), self.replicated) for s, v in x_by_sensor.items()}
    results = self._compiled.result()(params, x, jax.device_put(rng, self.replicated))
    self.wait()
    self._drawn = self._worker.submit(
        lambda: save_reconstructions(path, self.model, jax.device_get(results), step, self.samples))

  def wait(self) -> None:
    """Waits for the figure being drawn; raises what drawing it raised."""
    if self._drawn is not None:
      drawn, self._drawn = self._drawn, None
      drawn.result()

  def close(self) -> None:
    try:
      self.wait()
    finally:
      self._worker.shutdown()
