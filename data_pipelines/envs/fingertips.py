"""Fingertips of the gripper: a registry sensor, its HPT-sim contact pad and its in-loop renderer.

A `Fingertip` couples one sensor of the registry (`htt_jax.sensors`) to HPT-sim's model of it:
  * its contact pad (`data_pipelines.sim.contact.Pad`: the gel's or skin's Winkler moduli, the
    gel's dome, the material's friction scale) on the dataset's physics grid (0.4 mm cells);
  * optical sensors: `LoopRenderer`, HPT-sim's `OpticalRenderer` (Taxim for gsmini and gelsight,
    the 9DTact model) rendering one frame per control step of every episode in one batch, each
    episode with its own noise stream;
  * taxel sensors: `TaxelStream`, `data_pipelines.sim.taxel.render` in streaming form (the same
    device constants, kernels, axis mixing, lag, drift, noise and quantisation), frame by frame.
Frames have the dataset's shape, rate and window length (what `htt_jax.encode` takes as a raw
window); optical frames are rendered at the stored resolution, by default the `small` preset's.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import cv2
import numpy as np

from data_pipelines.sim import contact as sim_contact
from data_pipelines.sim import episodes as sim_episodes
from data_pipelines.sim import optical as sim_optical
from data_pipelines.sim import simulator as sim_simulator
from data_pipelines.sim import taxel as sim_taxel
from htt_jax import sensors

DEFAULT_OPTICAL_SHAPE = sim_simulator.PRESETS["small"].optical_shape  # (72, 96): the main job's store
SIMULATED = tuple(sorted(sim_optical.MODELS) + sorted(sim_taxel.MODELS))
CELL_MM = sim_episodes.PHYSICS_CELL_MM  # the dataset's contact grid


def check_sensor(name: str) -> None:
  """Raises ValueError naming `name` unless HPT-sim has a model of that registered sensor."""
  if name not in SIMULATED:
    raise ValueError(f"unknown fingertip sensor {name!r}; sensors with a simulation model: {list(SIMULATED)}")


class LoopRenderer(sim_optical.OpticalRenderer):
  """`OpticalRenderer.render` for a batch of frames that belong to different episodes.

  The appearance model, markers, exposure gain and camera noise are the parent's, applied in the
  same order; each frame takes its gain and noise from its own episode's generator, so a frame
  does not depend on the other frames of the batch (`render` draws one gain for a whole batch).
  Frames with no contact reuse the renderer's contact-free image (Taxim's output is the same for
  every height map that stays off the gel), so only touching fingertips cost a Taxim render.
  """

  def __init__(self, model: sim_optical.OpticalModel, shape: tuple[int, int]):
    super().__init__(model, shape)
    far = np.full((1,) + self.shape, 10.0, np.float32)
    self.background = self._appearance(far, np.zeros(far.shape + (2,), np.float32))[0]

  def _appearance(self, height_mm: np.ndarray, shift_mm: np.ndarray) -> np.ndarray:
    if self.model.appearance == "taxim":
      return self._render_taxim(height_mm)
    return self._render_dtact(height_mm, shift_mm)

  def appearance(self, height_mm: np.ndarray, shift_mm: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """float32 [F, H, W, 3] the gel's image before markers and noise.

    Args:
      height_mm: [F, H, W] height maps in Taxim's convention (sim.optical's module docstring).
      shift_mm: [F, H, W, 2] tangential displacement of the gel surface, mm.
      contact: [F] bool, whether the object touches the gel in that frame.
    """
    img = np.empty(height_mm.shape + (3,), np.float32)
    touching = np.flatnonzero(contact)
    img[~contact] = self.background
    if touching.size:
      img[touching] = self._appearance(height_mm[touching], shift_mm[touching])
    return img

  def finish(self, image: np.ndarray, shift_mm: np.ndarray, rngs: list[np.random.Generator]) -> np.ndarray:
    """uint8 [F, H, W, 3] frames: markers moved by `shift_mm`, then frame i's gain and noise from rngs[i]."""
    if self.markers is not None:
      cover = np.stack([self._warp(self.markers, s) for s in shift_mm])
      image = image * (1.0 - self.model.marker_darkness * cover[..., None])
    gain = np.empty(len(rngs))
    frames = np.empty(image.shape)
    for i, rng in enumerate(rngs):  # the parent's draws, in its order, from each frame's own stream
      gain[i] = 1.0 + rng.normal(0, 0.01)
      frames[i] = rng.normal(0.0, self.model.noise_std, size=image.shape[1:])
    frames += np.multiply(image * 255.0, gain[:, None, None, None])  # the parent's (image * 255 * gain) + noise
    np.round(frames, out=frames)
    np.clip(frames, 0, 255, out=frames)
    return frames.astype(np.uint8)

  def render_each(self, height_mm: np.ndarray, shift_mm: np.ndarray, contact: np.ndarray,
                  rngs: list[np.random.Generator]) -> np.ndarray:
    """uint8 [F, H, W, 3]: `appearance` then `finish` (frame i's noise from rngs[i])."""
    return self.finish(self.appearance(height_mm, shift_mm, contact), shift_mm, rngs)


@dataclasses.dataclass
class TaxelState:
  """The stream state of E episodes: filter memory, drift, and the frame clock."""

  lag: np.ndarray        # [E, n, 3] first-order filter output (skin viscoelasticity)
  walk: np.ndarray       # [E, n, 3] random-walk drift so far
  ramp_rate: np.ndarray  # [E] thermal drift, output units / s
  frame: np.ndarray      # [E] index of the next frame (the reference frame is frame 0)


class TaxelStream:
  """`sim.taxel.render`, frame by frame: same device, kernels, mixing, lag, drift and noise.

  `sim.taxel.render` filters a whole episode at once (`scipy.signal.lfilter`, starting at rest);
  here the same first-order recursion y = a x + (1 - a) y' carries its state across control steps.
  Each episode draws its drift and noise from its own generator.
  """

  def __init__(self, name: str, cell_xy: np.ndarray, cell_area: float):
    self.model = sim_taxel.MODELS[name]
    self.device = sim_taxel.device(self.model)
    k_n, k_t, k_gx, k_gy = sim_taxel.kernels(self.model, cell_xy, cell_area)
    self.k_normal = np.ascontiguousarray(np.concatenate([k_n, k_gx, k_gy]))  # [3n, C]
    self.k_shear = k_t                                                       # [n, C]
    self.taxels = len(k_n)
    self.dt = 1.0 / self.model.rate_hz
    self.alpha = 1.0 - math.exp(-1.0 / (self.model.lag_s * self.model.rate_hz))

  def start(self, rngs: list[np.random.Generator]) -> tuple[TaxelState, np.ndarray]:
    """(fresh stream states of len(rngs) episodes, their contact-free reference frames [E, 3n] = frame 0)."""
    e, n = len(rngs), self.taxels
    state = TaxelState(np.zeros((e, n, 3)), np.zeros((e, n, 3)),
                       np.array([rng.normal(0.0, self.model.thermal_drift) for rng in rngs]), np.zeros(e, np.int64))
    return state, self.frames(state, np.arange(e), np.zeros((e, 1, n, 3)), rngs)[:, 0]

  def response(self, pressure: np.ndarray, traction: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """[S, n, 3] one episode's transducer response (gain and axis mixing, before the skin's lag).

    Args:
      pressure: [S, c] N/mm^2 on the pad cells `cells` (flat indices into the kernels' grid).
      traction: [S, c, 2] N/mm^2.
      cells: [c] int.
    """
    m, n, steps = self.model, self.taxels, len(pressure)
    if not len(cells):
      return np.zeros((steps, n, 3))
    normal = pressure @ self.k_normal[:, cells].T                      # [S, 3n]
    shear = np.ascontiguousarray(traction.transpose(2, 0, 1)).reshape(2 * steps, -1) @ self.k_shear[:, cells].T
    sx, sy = shear[:steps], shear[steps:]
    z, gx, gy = normal[:, :n], normal[:, n:2 * n], normal[:, 2 * n:]
    c = m.geometric_crosstalk
    raw = np.stack([m.gain_xy * sx + c * m.gain_z * gx, m.gain_xy * sy + c * m.gain_z * gy, m.gain_z * z], axis=-1)
    raw = raw * self.device.gain[None]
    mix = self.device.mixing  # [n, 3, 3]: out_i = sum_j mix[i, j] in_j, summed in the order j = 0, 1, 2
    return np.stack([mix[:, i, 0] * raw[..., 0] + mix[:, i, 1] * raw[..., 1] + mix[:, i, 2] * raw[..., 2]
                     for i in range(3)], axis=-1)

  def frames(self, state: TaxelState, idx: np.ndarray, response: np.ndarray, rngs: list) -> np.ndarray:
    """float32 [E, S, 3n] the next S frames of episodes idx from their responses [E, S, n, 3];
    advances their `state`; rngs: the episodes' generators."""
    m, steps = self.model, response.shape[1]
    lagged = np.empty_like(response)
    lag = state.lag[idx]
    for i in range(steps):
      lag = self.alpha * response[:, i] + (1.0 - self.alpha) * lag
      lagged[:, i] = lag
    state.lag[idx] = lag
    shape = response.shape[1:]
    steps_walk = np.stack([rng.normal(0.0, m.drift_std * math.sqrt(self.dt), size=shape) for rng in rngs])
    noise = np.stack([rng.normal(0.0, m.noise_std, size=shape) for rng in rngs])
    walk = state.walk[idx][:, None] + np.cumsum(steps_walk, axis=1)
    state.walk[idx] = walk[:, -1]
    t = (state.frame[idx][:, None] + np.arange(steps))[..., None, None] * self.dt
    state.frame[idx] += steps
    out = lagged + self.device.offset + walk + state.ramp_rate[idx][:, None, None, None] * t + noise
    if m.quantum > 0:
      out = np.round(out / m.quantum) * m.quantum
    return out.reshape(len(idx), steps, -1).astype(np.float32)


class Fingertip:
  """One fingertip: a registry sensor with its pad geometry and renderer.

  Attributes:
    name, spec: the sensor and its registry entry.
    pad: its contact pad on the physics grid; friction_scale: the gel's / skin's friction factor.
    cell_x, cell_y, dome: [C] physics cell centres (mm) and gel recession (mm), row-major.
    frame_shape, window_shape, dtype: of its raw frames and 0.2 s windows, as the store holds them.
    renderer: `LoopRenderer` (optical; render-grid coordinates render_x, render_y [H, W]);
      stream: `TaxelStream` (taxel); both built on first use.
  """

  def __init__(self, name: str, optical_shape: tuple[int, int] = DEFAULT_OPTICAL_SHAPE, cell_mm: float = CELL_MM):
    check_sensor(name)
    self.name, self.spec = name, sensors.get(name)
    if self.spec.is_optical:
      model = sim_optical.MODELS[name]
      width, height = model.width_mm, model.height_mm
      grid_shape = (int(round(height / cell_mm)), int(round(width / cell_mm)))
      dome = sim_optical.dome(model, grid_shape)
      stiffness = (model.normal_stiffness, model.shear_stiffness)
    else:
      model = sim_taxel.MODELS[name]
      width, height = model.pad_mm
      dome = None
      stiffness = (model.normal_stiffness, model.shear_stiffness)
    self.friction_scale = model.friction_scale
    self.pad = sim_contact.Pad(width, height, cell_mm, stiffness[0], stiffness[1], dome)
    x, y = self.pad.grid()
    self.cell_x, self.cell_y = x.ravel().astype(np.float64), y.ravel().astype(np.float64)
    self.dome = self.pad.dome().ravel().astype(np.float64)
    t = self.spec.frames_per_window
    if self.spec.is_optical:
      self.frame_shape = tuple(optical_shape) + (3,)
      self.dtype = np.dtype(np.uint8)
      self.render_x, self.render_y = sim_contact.grid(tuple(optical_shape), width, height)
    else:
      self.frame_shape = self.spec.frame_shape
      self.dtype = np.dtype(np.float32)
    self._model = model
    self.window_shape = (t,) + self.frame_shape

  @functools.cached_property
  def renderer(self) -> LoopRenderer | None:
    """The optical renderer (built on first use: Taxim compiles its programs then)."""
    return LoopRenderer(self._model, self.frame_shape[:2]) if self.is_optical else None

  @functools.cached_property
  def stream(self) -> TaxelStream | None:
    """The taxel stream (taxel fingertips)."""
    if self.is_optical:
      return None
    return TaxelStream(self.name, np.stack([self.cell_x, self.cell_y], -1), self.pad.cell_area)

  @property
  def is_optical(self) -> bool:
    return self.spec.is_optical

  @property
  def cells(self) -> int:
    return len(self.cell_x)

  def texel_mm(self) -> float:
    """Texture raster resolution: fine enough for the render grid (as the dataset's episodes)."""
    if not self.is_optical:
      return self.pad.cell_mm
    return float(np.clip(self.pad.width_mm / self.frame_shape[1], 0.06, self.pad.cell_mm))

  def stretch_field(self, sx: np.ndarray, sy: np.ndarray) -> np.ndarray:
    """[H, W, 2] gel surface displacement at render resolution from the physics cells' stretch [C]
    (as the dataset's episodes: spread by the elastomer over ~1 mm, a stuck patch keeps its own)."""
    ny, nx = self.pad.shape
    f = np.stack([sx, sy], -1).reshape(ny, nx, 2).astype(np.float32)
    spread = cv2.GaussianBlur(f, (0, 0), 1.0 / self.pad.cell_mm)
    spread = np.where(np.abs(f) > np.abs(spread), f, spread)
    h, w = self.frame_shape[:2]
    return cv2.resize(spread, (w, h), interpolation=cv2.INTER_LINEAR)
