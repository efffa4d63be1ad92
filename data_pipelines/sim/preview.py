"""A contact sheet of an HPT dataset: one row per split, to look at what the data holds.

  python -m data_pipelines.preview DIR --out sheet.png [--seed N]

Each row shows one optical and one taxel episode of the split at the moment of peak contact:
the raw optical frame, the reference-subtracted frame (what the model sees), the taxel array as
a heat map of the normal channels with the shear channels as arrows, and a trace over the
episode: the force rig's F/T wrench with the slip classes as background colours (force, slip),
or the normal-force proxies of the two sensors of a pair (pretrain, classification).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from data_pipelines.store import hpt_store, zarr_arrays
from data_pipelines.store.episode import SLIP_CLASSES, SPLITS
from htt_jax import sensors as sensor_registry

SLIP_COLOURS = {0: "#d9f0d3", 1: "#fee08b", 2: "#f4a582"}  # static, incipient, slide


def read_episode(dataset_dir, episode_id: str) -> dict:
  """One episode's whole streams, read from its shard.

  Returns:
    {"episode_id", "split", "object_name", "motion", "sensors", "frames": {s: [T, ...]},
     "timestamps": {s: [T]}, "reference": {s: frame}, "wrench": [T_w, 6] | None,
     "wrench_timestamps", "slip"}.
  """
  root = Path(dataset_dir)
  manifest = hpt_store.read_manifest(root)
  for shard in manifest["shards"]:
    sdir = root / "shards" / shard["name"]
    table = json.loads((sdir / "shard.json").read_text())
    ids = table["episodes"]["episode_id"]
    if episode_id not in ids:
      continue
    row = ids.index(episode_id)
    out = {"episode_id": episode_id, "object_name": table["episodes"]["object_name"][row],
           "motion": table["episodes"]["motion"][row], "sensors": table["episodes"]["sensors"][row],
           "frames": {}, "timestamps": {}, "reference": {}, "wrench": None, "slip": None,
           "wrench_timestamps": None}
    out["split"] = SPLITS[int(zarr_arrays.read_all(sdir / "episodes" / "split")[row])]
    for s in out["sensors"]:
      k = int(np.flatnonzero(zarr_arrays.read_all(sdir / "streams" / s / "episodes") == row)[0])
      offsets = zarr_arrays.read_all(sdir / "streams" / s / "offsets")
      lo, hi = int(offsets[k]), int(offsets[k + 1])
      path = sdir / "streams" / s / "frames"
      out["frames"][s] = zarr_arrays.read_rows(path, zarr_arrays.open_array(path), lo, hi)
      out["timestamps"][s] = zarr_arrays.read_all(sdir / "streams" / s / "timestamps")[lo:hi]
      out["reference"][s] = zarr_arrays.read_all(sdir / "streams" / s / "reference")[k]
    owners = zarr_arrays.read_all(sdir / "labels" / "episodes")
    if row in owners:
      k = int(np.flatnonzero(owners == row)[0])
      offsets = zarr_arrays.read_all(sdir / "labels" / "offsets")
      lo, hi = int(offsets[k]), int(offsets[k + 1])
      out["wrench"] = zarr_arrays.read_all(sdir / "labels" / "wrench")[lo:hi]
      out["wrench_timestamps"] = zarr_arrays.read_all(sdir / "labels" / "wrench_timestamps")[lo:hi]
      out["slip"] = zarr_arrays.read_all(sdir / "labels" / "slip")[lo:hi]
    return out
  raise KeyError(f"{root}: no episode {episode_id!r} in any shard")


def normal_proxy(sensor: str, frames: np.ndarray, reference: np.ndarray) -> np.ndarray:
  """[T] a sensor's contact-strength signal: sum of taxel z channels, or mean |frame - reference|.

  Optical differences are averaged over 4 x 4 blocks before the magnitude is taken, so camera
  noise (zero-mean) mostly cancels and a contact-free frame reads close to 0.
  """
  spec = sensor_registry.get(sensor)
  diff = frames.astype(np.float32) - reference.astype(np.float32)
  if spec.is_optical:
    t, h, w, c = diff.shape
    blocks = diff[:, : h // 4 * 4, : w // 4 * 4].reshape(t, h // 4, 4, w // 4, 4, c).mean(axis=(2, 4))
    return np.abs(blocks).mean(axis=(1, 2, 3))
  return diff.reshape(len(diff), -1, 3)[..., 2].sum(-1)


def _episodes_by_split(dataset_dir) -> dict[str, list[tuple[str, list[str], str]]]:
  root = Path(dataset_dir)
  out: dict[str, list] = {s: [] for s in SPLITS}
  for shard in hpt_store.read_manifest(root)["shards"]:
    sdir = root / "shards" / shard["name"]
    table = json.loads((sdir / "shard.json").read_text())["episodes"]
    splits = zarr_arrays.read_all(sdir / "episodes" / "split")
    for eid, sens, motion, code in zip(table["episode_id"], table["sensors"], table["motion"], splits):
      out[SPLITS[int(code)]].append((eid, sens, motion))
  return out


def _pick(candidates, want_optical: bool, rng, motion: str | None = None) -> str | None:
  pool = [c for c in candidates
          if any(sensor_registry.get(s).is_optical == want_optical for s in c[1])]
  if motion:
    pool = [c for c in pool if c[2] == motion] or pool
  if not pool:
    return None
  return pool[int(rng.integers(len(pool)))][0]


def _peak(ep: dict, sensor: str) -> int:
  return int(np.argmax(normal_proxy(sensor, ep["frames"][sensor], ep["reference"][sensor])))


def _draw_optical(ax_raw, ax_diff, ep: dict, sensor: str) -> None:
  k = _peak(ep, sensor)
  frame, ref = ep["frames"][sensor][k], ep["reference"][sensor]
  diff = frame.astype(np.float32) - ref.astype(np.float32)
  scale = max(8.0, np.percentile(np.abs(diff), 99.5))
  ax_raw.imshow(frame)
  ax_raw.set_title(f"{sensor} raw, t={ep['timestamps'][sensor][k]:.2f}s\n{ep['object_name']} / {ep['motion']}",
                   fontsize=7)
  ax_diff.imshow(np.clip(0.5 + 0.5 * diff / scale, 0, 1))
  ax_diff.set_title(f"{sensor} - reference (x{127 / scale:.1f})", fontsize=7)


def _draw_taxel(ax, ep: dict, sensor: str) -> None:
  spec = sensor_registry.get(sensor)
  rows = cols = int(round(np.sqrt(spec.channels // 3)))
  k = _peak(ep, sensor)
  d = (ep["frames"][sensor][k] - ep["reference"][sensor]).reshape(rows, cols, 3)
  im = ax.imshow(d[..., 2], cmap="magma", vmin=min(0.0, d[..., 2].min()))
  yy, xx = np.mgrid[0:rows, 0:cols]
  ax.quiver(xx, yy, d[..., 0], d[..., 1], color="cyan", angles="xy", scale_units="xy",
            scale=max(np.abs(d[..., :2]).max(), 1e-9) * 1.5)
  ax.set_title(f"{sensor} z (colour), x/y (arrows)\nt={ep['timestamps'][sensor][k]:.2f}s "
               f"{ep['object_name']}", fontsize=7)
  ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.02)


def _draw_trace(ax, ep: dict) -> None:
  if ep["wrench"] is not None:
    t, w = ep["wrench_timestamps"], ep["wrench"]
    if ep["slip"] is not None and (ep["slip"] >= 0).any():
      labels = ep["slip"]
      edges = np.flatnonzero(np.diff(labels)) + 1
      for a, b in zip(np.concatenate([[0], edges]), np.concatenate([edges, [len(labels)]])):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color=SLIP_COLOURS.get(int(labels[a]), "white"), lw=0)
      counts = np.bincount(labels[labels >= 0], minlength=3)
      ax.text(0.01, 0.97, " ".join(f"{c}:{n / counts.sum():.0%}" for c, n in zip(SLIP_CLASSES, counts)),
              transform=ax.transAxes, fontsize=6, va="top")
    for i, (name, colour) in enumerate(zip(("fx", "fy", "fz"), ("C0", "C1", "C2"))):
      ax.plot(t, w[:, i], colour, lw=0.8, label=name)
    ax.plot(t, np.hypot(w[:, 0], w[:, 1]), "k--", lw=0.6, label="|shear|")
    ax.set_ylabel("N", fontsize=7)
    ax.set_title(f"F/T wrench {ep['episode_id']} ({ep['object_name']})", fontsize=7)
  else:
    for s in ep["sensors"]:
      proxy = normal_proxy(s, ep["frames"][s], ep["reference"][s])
      ax.plot(ep["timestamps"][s], proxy / max(np.abs(proxy).max(), 1e-9), lw=0.9, label=f"{s}")
    ax.set_title(f"normal-force proxies (normalised) {ep['episode_id']}", fontsize=7)
  ax.legend(fontsize=6, loc="lower right")
  ax.set_xlabel("s", fontsize=7)
  ax.tick_params(labelsize=6)


def make_sheet(dataset_dir, out_path, seed: int = 0) -> Path:
  """Draws the contact sheet of `dataset_dir` to `out_path` (PNG); returns the path."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rng = np.random.default_rng(seed)
  by_split = _episodes_by_split(dataset_dir)
  splits = [s for s in SPLITS if by_split[s]]
  fig, axes = plt.subplots(len(splits), 5, figsize=(17, 3.3 * len(splits)),
                           gridspec_kw={"width_ratios": [1, 1, 1, 1.8, 1.8]})
  axes = np.atleast_2d(axes)
  for r, split in enumerate(splits):
    row = axes[r]
    motion = "slide" if split == "slip" else None
    opt_id = _pick(by_split[split], True, rng, motion)
    tax_id = _pick(by_split[split], False, rng, motion)
    opt = read_episode(dataset_dir, opt_id) if opt_id else None
    tax = read_episode(dataset_dir, tax_id) if tax_id else None
    if opt is not None:
      o = next(s for s in opt["sensors"] if sensor_registry.get(s).is_optical)
      _draw_optical(row[0], row[1], opt, o)
      _draw_trace(row[3], opt)
    if tax is not None:
      t = next(s for s in tax["sensors"] if not sensor_registry.get(s).is_optical)
      _draw_taxel(row[2], tax, t)
      _draw_trace(row[4], tax)
    for ax in row[:3]:
      ax.set_xticks([])
      ax.set_yticks([])
    row[0].set_ylabel(split, fontsize=11, fontweight="bold")
  fig.suptitle(f"HPT dataset {Path(dataset_dir).name}: one row per split "
               f"(slip colours: static green, incipient yellow, slide red)", fontsize=10)
  fig.tight_layout()
  out_path = Path(out_path)
  out_path.parent.mkdir(parents=True, exist_ok=True)
  tmp = out_path.with_name(f".{out_path.stem}.tmp.png")
  fig.savefig(tmp, dpi=110)
  plt.close(fig)
  tmp.replace(out_path)
  return out_path
