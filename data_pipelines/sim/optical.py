"""HPT-sim optical sensors: GelSight Mini and GelSight through Taxim, 9DTact with its own look.

All optical models render a batch of gel height maps (Taxim's convention: mm from the gel's
highest point, smaller is closer to the camera, contact where the object is below the gel
surface) plus the gel surface's tangential displacement into uint8 RGB frames:
  * `gsmini`: Taxim (JAX backend) with its bundled GelSight Mini calibration, flat gel, a 7 x 9
    grid of black tracking markers that move with the gel surface (they make shear visible);
  * `gelsight`: Taxim with its GelSight (R1.5-style) calibration: domed gel, a denser 11 x 14
    marker grid; held out of pretraining (the registry's `pretrain=False`);
  * `dtact9`: 9DTact's translucent white-light gel, rendered here directly: the camera sees
    the gel darken where it is compressed (thinner scattering layer), a warm-white background
    with vignetting, no markers, and the bulk of the gel sheared by half the surface motion.
Camera noise is added per frame. Frames of any resolution: the height map's shape sets it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import warnings
import zlib

import cv2
import numpy as np

TAXIM_WIDTH_MM = 640 * 0.0295  # Taxim's calibrations: 640 x 480 px at 0.0295 mm/px
TAXIM_HEIGHT_MM = 480 * 0.0295
RENDER_BATCH = 16  # Taxim batches are padded to this size so each shape compiles once


@dataclasses.dataclass(frozen=True)
class OpticalModel:
  """Constants of one optical sensor model.

  Attributes:
    name: registry name.
    appearance: "taxim" or "dtact".
    calibration: Taxim calibration folder name ("gelsight_mini" | "gelsight"), taxim only.
    width_mm, height_mm: field of view on the gel.
    normal_stiffness, shear_stiffness: the gel's Winkler moduli, N/mm^3.
    friction_scale: multiplies the object's friction (gel material).
    marker_grid: (rows, cols) of tracking markers, (0, 0) for none.
    marker_sigma_mm, marker_darkness: marker blob size and how much light it blocks.
    dome_radius_mm: radius of curvature of the gel (dtact only; Taxim's calibration has its own).
    noise_std: camera noise std in 8-bit units.
  """

  name: str
  appearance: str
  calibration: str
  width_mm: float
  height_mm: float
  normal_stiffness: float
  shear_stiffness: float
  friction_scale: float
  marker_grid: tuple[int, int]
  marker_sigma_mm: float
  marker_darkness: float
  dome_radius_mm: float
  noise_std: float


GSMINI = OpticalModel(
    name="gsmini", appearance="taxim", calibration="gelsight_mini", width_mm=TAXIM_WIDTH_MM,
    height_mm=TAXIM_HEIGHT_MM, normal_stiffness=1.0, shear_stiffness=0.6, friction_scale=1.0,
    marker_grid=(7, 9), marker_sigma_mm=0.28, marker_darkness=0.7, dome_radius_mm=math.inf,
    noise_std=1.5)
GELSIGHT = OpticalModel(
    name="gelsight", appearance="taxim", calibration="gelsight", width_mm=TAXIM_WIDTH_MM,
    height_mm=TAXIM_HEIGHT_MM, normal_stiffness=1.2, shear_stiffness=0.7, friction_scale=0.9,
    marker_grid=(11, 14), marker_sigma_mm=0.2, marker_darkness=0.8, dome_radius_mm=math.inf,
    noise_std=2.0)
DTACT9 = OpticalModel(
    name="dtact9", appearance="dtact", calibration="", width_mm=24.0, height_mm=18.0,
    normal_stiffness=0.7, shear_stiffness=0.4, friction_scale=0.95, marker_grid=(0, 0),
    marker_sigma_mm=0.0, marker_darkness=0.0, dome_radius_mm=45.0, noise_std=2.0)
MODELS = {m.name: m for m in (GSMINI, GELSIGHT, DTACT9)}


def configure_worker_jax(threads: int = 1, cache_dir: str | None = None) -> None:
  """Sets up JAX in a simulator worker process (call before jax is imported there).

  JAX runs on the CPU, XLA on `threads` cores so parallel workers do not oversubscribe the machine, and
  JAX's persistent compilation cache is switched on (Taxim's constructor and renderer compile
  dozens of programs; with the cache a later run starts in a fraction of the time). Only ever
  called in processes the simulator spawned, never in the caller's.
  """
  flags = os.environ.get("XLA_FLAGS", "")
  if "intra_op_parallelism_threads" not in flags:
    os.environ["XLA_FLAGS"] = (flags + f" --xla_cpu_multi_thread_eigen={'true' if threads > 1 else 'false'}"
                               f" intra_op_parallelism_threads={threads}").strip()
  # The simulator is a CPU program: many workers must not each grab an accelerator's memory.
  os.environ["JAX_PLATFORMS"] = "cpu"
  import jax
  cache_dir = cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
      os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "htt_jax", "jax_compile")
  try:
    os.makedirs(cache_dir, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  except (OSError, AttributeError):  # read-only home or an older jax: just compile
    pass


@functools.lru_cache(maxsize=None)
def _taxim(calibration: str):
  import taxim  # imported lazily: jax start-up is only paid by workers that render
  folder = {"gelsight_mini": taxim.CALIB_GELSIGHT_MINI, "gelsight": taxim.CALIB_GELSIGHT}[calibration]
  with warnings.catch_warnings():  # Taxim's constructor warns about a deprecated jax API
    warnings.simplefilter("ignore")
    return taxim.Taxim(calib_folder=folder, backend="jax")


@functools.lru_cache(maxsize=None)
def _taxim_gel_recession(calibration: str) -> np.ndarray:
  """[480, 640] how far Taxim's gel surface recedes from its top point, mm (0 = flat gel)."""
  import taxim
  folder = {"gelsight_mini": taxim.CALIB_GELSIGHT_MINI, "gelsight": taxim.CALIB_GELSIGHT}[calibration]
  g = np.load(folder / "gelmap.npy").astype(np.float32) * 0.0295
  return g.max() - g


def dome(model: OpticalModel, shape: tuple[int, int]) -> np.ndarray:
  """[H, W] gel recession (mm) on a raster covering the field of view; physics uses the same."""
  if model.appearance == "taxim":
    return cv2.resize(_taxim_gel_recession(model.calibration), (shape[1], shape[0]),
                      interpolation=cv2.INTER_AREA)
  if not math.isfinite(model.dome_radius_mm):
    return np.zeros(shape, np.float32)
  from data_pipelines.sim.contact import grid
  x, y = grid(shape, model.width_mm, model.height_mm)
  return ((x * x + y * y) / (2 * model.dome_radius_mm)).astype(np.float32)


def _markers(model: OpticalModel, shape: tuple[int, int]) -> np.ndarray:
  """[H, W] marker coverage in [0, 1] of the undeformed gel."""
  from data_pipelines.sim.contact import grid
  x, y = grid(shape, model.width_mm, model.height_mm)
  rows, cols = model.marker_grid
  out = np.zeros(shape, np.float32)
  mx = (np.arange(cols) - (cols - 1) / 2) * (model.width_mm / cols)
  my = (np.arange(rows) - (rows - 1) / 2) * (model.height_mm / rows)
  px = model.width_mm / shape[1]
  sigma = max(model.marker_sigma_mm, 0.5 * px)  # a marker never vanishes between pixels
  for cy in my:
    for cx in mx:
      out = np.maximum(out, np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma ** 2)))
  return out


@functools.lru_cache(maxsize=None)
def _dtact_background(shape: tuple[int, int]) -> np.ndarray:
  """[H, W, 3] float 9DTact background: warm white, vignetted, with the gel's fixed grain."""
  rng = np.random.default_rng(zlib.crc32(b"dtact9-background"))
  h, w = shape
  yy, xx = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
  vignette = 1.0 - 0.28 * (xx ** 2 + yy ** 2) ** 1.2
  low = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), max(h, w) / 6)
  low /= max(np.abs(low).max(), 1e-6)
  grain = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), max(0.6, w / 300))
  grain /= max(grain.std(), 1e-6)
  base = np.array([206.0, 199.0, 188.0]) / 255.0  # translucent silicone under white LEDs
  shade = vignette * (1 + 0.04 * low + 0.012 * grain) - 0.06 * yy  # light enters from the top
  return (shade[..., None] * base).astype(np.float32)


class OpticalRenderer:
  """Renders frames of one optical model at one resolution (cached per worker)."""

  def __init__(self, model: OpticalModel, shape: tuple[int, int]):
    self.model, self.shape = model, tuple(shape)
    self.px_mm = model.width_mm / shape[1]
    self.dome = dome(model, self.shape)
    self.markers = _markers(model, self.shape) if model.marker_grid[0] else None
    yy, xx = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    self._grid_px = (xx.astype(np.float32), yy.astype(np.float32))

  def render(self, height_mm: np.ndarray, shift_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """uint8 [F, H, W, 3] frames.

    Args:
      height_mm: [F, H, W] object height maps in Taxim's convention (see module docstring).
      shift_mm: [F, H, W, 2] tangential displacement of the gel surface (x, y), mm.
      rng: camera noise.
    """
    if height_mm.shape[1:] != self.shape:
      raise ValueError(f"{self.model.name}: height maps are {height_mm.shape[1:]}, renderer is {self.shape}")
    if self.model.appearance == "taxim":
      img = self._render_taxim(height_mm)
    else:
      img = self._render_dtact(height_mm, shift_mm)
    if self.markers is not None:
      cover = np.stack([self._warp(self.markers, s) for s in shift_mm])
      img = img * (1.0 - self.model.marker_darkness * cover[..., None])
    gain = 1.0 + rng.normal(0, 0.01)  # exposure differs slightly between episodes
    img = img * 255.0 * gain + rng.normal(0.0, self.model.noise_std, size=img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)

  def _warp(self, image: np.ndarray, shift_mm: np.ndarray) -> np.ndarray:
    gx, gy = self._grid_px
    mx = gx - shift_mm[..., 0] / self.px_mm
    my = gy - shift_mm[..., 1] / self.px_mm
    return cv2.remap(image, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)

  def _render_taxim(self, height_mm: np.ndarray) -> np.ndarray:
    sim = _taxim(self.model.calibration)
    out = []
    for i in range(0, len(height_mm), RENDER_BATCH):
      batch = height_mm[i:i + RENDER_BATCH]
      n = len(batch)
      if n < RENDER_BATCH:  # pad with far-away (contact-free) maps to keep one compiled shape
        batch = np.concatenate([batch, np.full((RENDER_BATCH - n,) + batch.shape[1:], 10.0, np.float32)])
      out.append(np.asarray(sim.render(batch.astype(np.float32), with_shadow=False))[:n])
    return np.concatenate(out).astype(np.float32)

  def _render_dtact(self, height_mm: np.ndarray, shift_mm: np.ndarray) -> np.ndarray:
    px = self.px_mm
    bg = _dtact_background(self.shape)
    frames = np.empty(height_mm.shape + (3,), np.float32)
    for i, (hm, shift) in enumerate(zip(height_mm, shift_mm)):
      # Gel compression, spread by the elastomer (a soft layer never shows a sharp step).
      comp = np.maximum(-(hm + self.dome), 0.0).astype(np.float32)
      spread = cv2.GaussianBlur(comp, (0, 0), 1.0 / px)
      comp = np.maximum(comp, 0.85 * spread)
      comp = cv2.GaussianBlur(comp, (0, 0), max(0.5, 0.08 / px))
      comp = self._warp(comp, 0.5 * shift)  # the camera sees the gel's bulk, sheared by half
      dark = 1.0 - np.exp(-comp / 0.5)  # saturates over ~1 mm of compression
      gy, gx = np.gradient(comp, px)
      shade = 1.0 + 0.35 * np.tanh(0.8 * gx - 0.5 * gy)  # side light catches slopes
      tint = np.array([0.98, 1.0, 1.04], np.float32)  # compressed gel looks slightly cooler
      frames[i] = bg * (1.0 - 0.72 * dark[..., None] * tint) * shade[..., None]
    return frames
