"""HPT-sim episodes: an object, a motion and sensors in, an `Episode` out.

`simulate_side` runs the contact mechanics of one object side against one sensor's pad over a
`Track` (Winkler pressure, brush-model friction, wrench). The episode builders put sides
together:
  * `pair_episode`: a UMI grasp seen by the two sensors of a pair on opposite fingers (one grasp
    force, each sensor its own side of the object), for the pretrain and classification splits;
  * `rig_episode`: one sensor probed on the force/slip rig with a 6-D F/T ground truth (force and
    slip splits; slip classes from `data_pipelines.slip_labels.label_slip`);
  * `single_episode`: an unlabelled single-sensor grasp (the held-out `gelsight`'s adaptation data).
Physics runs at the pair's taxel rate (100 Hz with Xela, 200 Hz with TAC-02) or at the F/T rate
(200 Hz) on the rig; taxel frames are resampled from it, optical frames rendered at 20 Hz.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from data_pipelines import slip_labels
from data_pipelines.sim import contact as sim_contact
from data_pipelines.sim import motions as sim_motions
from data_pipelines.sim import objects as sim_objects
from data_pipelines.sim import optical as sim_optical
from data_pipelines.sim import taxel as sim_taxel
from data_pipelines.store.episode import Episode
from htt_jax import sensors as sensor_registry

PHYSICS_CELL_MM = 0.4     # contact grid; texture finer than this reaches the taxels only on average
WRENCH_RATE_HZ = 200.0    # F/T sensor of the rig
OPTICAL_PHYSICS_HZ = 100.0  # physics rate of a pair's optical side (its frames are 20 Hz)
FT_NOISE = (0.02, 0.02, 0.03, 2e-4, 2e-4, 1e-4)  # F/T noise std (N, N, N, N*m, N*m, N*m)


@dataclasses.dataclass
class SideResult:
  """Contact of one object side with one pad over a track.

  Attributes:
    t: [T] physics times, s.
    depth: [T] indentation beyond first touch, mm (negative = lifted off).
    wrench: [T, 6] exact contact wrench (no sensor noise).
    area: [T] contact area, mm^2.
    slip_fraction: [T] fraction of the contact area that slips.
    cells: [c, 2] (x, y) of the cells that are ever in contact, mm.
    cell_index: [c] their flat indices in the pad grid.
    pressure: [T, c] N/mm^2 on those cells; traction: [T, c, 2] N/mm^2.
    stretch: [T, c, 2] gel surface tangential displacement, mm.
    zero: height offset (mm) that puts the first touch at depth 0; share: gel's share of the
      penetration (soft objects compress themselves).
    mu_static, mu_kinetic: friction coefficients in effect.
  """

  t: np.ndarray
  depth: np.ndarray
  wrench: np.ndarray
  area: np.ndarray
  slip_fraction: np.ndarray
  cells: np.ndarray
  cell_index: np.ndarray
  pressure: np.ndarray
  traction: np.ndarray
  stretch: np.ndarray
  zero: float
  share: float
  mu_static: float
  mu_kinetic: float


def sensor_pad(name: str) -> tuple[sim_contact.Pad, float]:
  """(contact pad, friction scale) of a registered sensor's simulation model."""
  if name in sim_optical.MODELS:
    m = sim_optical.MODELS[name]
    shape = (int(round(m.height_mm / PHYSICS_CELL_MM)), int(round(m.width_mm / PHYSICS_CELL_MM)))
    pad = sim_contact.Pad(m.width_mm, m.height_mm, PHYSICS_CELL_MM, m.normal_stiffness,
                          m.shear_stiffness, sim_optical.dome(m, shape))
    return pad, m.friction_scale
  if name in sim_taxel.MODELS:
    m = sim_taxel.MODELS[name]
    w, h = m.pad_mm
    return sim_contact.Pad(w, h, PHYSICS_CELL_MM, m.normal_stiffness, m.shear_stiffness), m.friction_scale
  raise KeyError(f"no simulation model for sensor {name!r}; simulated: "
                 f"{sorted(sim_optical.MODELS) + sorted(sim_taxel.MODELS)}")


def make_surface(side: sim_objects.Side, rng: np.random.Generator, track: sim_motions.Track,
                 pad: sim_contact.Pad, texel_mm: float) -> sim_objects.Surface:
  """Rasterises the side's texture over the patch of material the pad sweeps during `track`."""
  reach = math.hypot(pad.width_mm, pad.height_mm) / 2 + 1.0
  span = np.abs(track.material - track.material[0]).max() if len(track.t) else 0.0
  return sim_objects.Surface(side, rng, 2 * (reach + span), texel_mm)


def simulate_side(pad: sim_contact.Pad, surface: sim_objects.Surface, track: sim_motions.Track,
                  friction_scale: float = 1.0, mu_jitter: float = 1.0) -> SideResult:
  """Contact mechanics of `surface` pressed onto `pad` along `track` (see module docstring)."""
  side = surface.side
  x, y = pad.grid()
  dome = pad.dome()
  t = track.t
  gaps = surface_heights(surface, x, y, track.center, track.angle, track.material) + dome[None]
  k_contact = int(np.searchsorted(t, track.contact_start))
  k_contact = min(k_contact, len(t) - 1)
  zero = float(gaps[k_contact].min())
  gaps -= zero
  k_eff, share = sim_contact.series_stiffness(pad.normal_stiffness, side.stiffness)
  kt_eff, _ = sim_contact.series_stiffness(pad.shear_stiffness, 0.4 * side.stiffness)
  depth = sim_contact.depth_for_force(gaps[k_contact], track.force, k_eff, pad.cell_area)
  depth = np.where(t < track.contact_start, -sim_motions.LIFT_MM, depth).astype(np.float32)
  pen = sim_contact.penetration(gaps, depth)  # [T, ny, nx]
  ever = pen.max(axis=0).ravel() > 0
  cell_index = np.flatnonzero(ever)
  cells = np.stack([x.ravel()[cell_index], y.ravel()[cell_index]], -1)
  pressure = (pen.reshape(len(t), -1)[:, cell_index] * k_eff).astype(np.float32)  # [T, c]
  mu_s = side.friction * friction_scale * mu_jitter
  mu_k = mu_s * side.kinetic_ratio
  brush = sim_contact.Brush((len(cell_index),), kt_eff, mu_s, mu_k)
  cx, cy = cells[:, 0], cells[:, 1]
  # Displacement of the object's surface over each step, all steps at once: [T, c].
  dx, dy = sim_contact.rigid_displacement(cx, cy, track.material[:-1], track.angle[:-1],
                                          track.material[1:], track.angle[1:])
  zeros = np.zeros((1, len(cell_index)), np.float32)
  dx, dy = np.concatenate([zeros, dx]), np.concatenate([zeros, dy])
  stretch = np.empty(pressure.shape + (2,), np.float32)
  slipping = np.empty(pressure.shape, bool)
  for k in range(len(t)):
    brush.step_xy(pressure[k], dx[k], dy[k])
    stretch[k, :, 0], stretch[k, :, 1] = brush.stretch_xy
    slipping[k] = brush.slipping
  traction = stretch * np.float32(kt_eff)
  in_contact = pressure > 0
  n_contact = in_contact.sum(1)
  area = n_contact * pad.cell_area
  slip_fraction = np.where(n_contact > 0, (slipping & in_contact).sum(1) / np.maximum(n_contact, 1), 0.0)
  wr = sim_contact.wrench(pressure[:, :, None], traction[:, :, None, :], cx[:, None], cy[:, None],
                          pad.cell_area)
  return SideResult(t, depth, wr, area.astype(np.float32), slip_fraction.astype(np.float32), cells,
                    cell_index, pressure, traction, stretch, zero, share, mu_s, mu_k)


def surface_heights(surface: sim_objects.Surface, x: np.ndarray, y: np.ndarray, centers: np.ndarray,
                    angles: np.ndarray, materials: np.ndarray) -> np.ndarray:
  """[T, H, W] object heights at the grid (x, y) for T poses."""
  out = np.empty((len(angles),) + x.shape, np.float32)
  for i in range(0, len(angles), 64):  # blocks bound the temporaries' memory
    out[i:i + 64] = surface.heights(x, y, centers[i:i + 64], angles[i:i + 64], materials[i:i + 64])
  return out


def resample(values: np.ndarray, t_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
  """Linear interpolation of `values` [T, ...] from times t_src to t_dst along axis 0."""
  pos = np.interp(t_dst, t_src, np.arange(len(t_src), dtype=np.float64))
  lo = np.floor(pos).astype(int)
  hi = np.minimum(lo + 1, len(t_src) - 1)
  w = (pos - lo).reshape((-1,) + (1,) * (values.ndim - 1))
  return (values[lo] * (1 - w) + values[hi] * w).astype(values.dtype)


# ---------------------------------------------------------------------------------------------
# Sensor outputs


_RENDERERS: dict = {}


def renderer(name: str, shape: tuple[int, int]) -> sim_optical.OpticalRenderer:
  key = (name, tuple(shape))
  if key not in _RENDERERS:
    _RENDERERS[key] = sim_optical.OpticalRenderer(sim_optical.MODELS[name], shape)
  return _RENDERERS[key]


def optical_frames(name: str, shape: tuple[int, int], pad: sim_contact.Pad, surface: sim_objects.Surface,
                   track: sim_motions.Track, res: SideResult, times: np.ndarray,
                   rng: np.random.Generator) -> np.ndarray:
  """uint8 [F, H, W, 3] frames of optical sensor `name` at `times`."""
  rend = renderer(name, shape)
  model = rend.model
  xr, yr = sim_contact.grid(shape, model.width_mm, model.height_mm)
  center, material, angle = track.pose_at(times)
  heights = surface_heights(surface, xr, yr, center, angle, material) - res.zero
  depth = resample(res.depth, res.t, times)
  gap = heights + rend.dome[None] - depth[:, None, None]  # < 0 where the object penetrates
  # Taxim's height map: object height over the gel top, minus depth; a soft object only
  # dents the gel by its share of the penetration.
  hm = np.where(gap < 0, res.share * gap - rend.dome[None], heights - depth[:, None, None])
  stretch = _stretch_field(pad, res, resample(res.stretch, res.t, times), shape)
  return rend.render(hm.astype(np.float32), stretch, rng)


def _stretch_field(pad: sim_contact.Pad, res: SideResult, stretch: np.ndarray,
                   shape: tuple[int, int]) -> np.ndarray:
  """[F, H, W, 2] gel surface displacement at render resolution, spread by the elastomer."""
  ny, nx = pad.shape
  full = np.zeros((len(stretch), ny * nx, 2), np.float32)
  full[:, res.cell_index] = stretch
  full = full.reshape(len(stretch), ny, nx, 2)
  sigma = 1.0 / pad.cell_mm  # the gel surface around a stuck patch is dragged along over ~1 mm
  out = np.empty((len(stretch),) + tuple(shape) + (2,), np.float32)
  for i, f in enumerate(full):
    spread = cv2.GaussianBlur(f, (0, 0), sigma)
    spread = np.where(np.abs(f) > np.abs(spread), f, spread)  # keep the stuck patch's own motion
    out[i] = cv2.resize(spread, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
  return out


def taxel_frames(name: str, res: SideResult, times: np.ndarray, pad: sim_contact.Pad,
                 rng: np.random.Generator) -> np.ndarray:
  """float32 [T, C] frames of taxel sensor `name` at `times`."""
  model = sim_taxel.MODELS[name]
  if len(res.t) == len(times) and np.allclose(res.t, times):
    p, q = res.pressure, res.traction
  else:
    p, q = resample(res.pressure, res.t, times), resample(res.traction, res.t, times)
  return sim_taxel.render(model, p, q, res.cells, pad.cell_area, rng)


def sensor_stream(name: str, shape: tuple[int, int], pad, surface, track, res, duration: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
  """(frames, timestamps) of one sensor over an episode."""
  spec = sensor_registry.get(name)
  times = sim_motions.sample_times(duration, spec.rate_hz)
  if spec.is_optical:
    return optical_frames(name, shape, pad, surface, track, res, times, rng), times
  return taxel_frames(name, res, times, pad, rng), times


# ---------------------------------------------------------------------------------------------
# Episodes


def window_starts(duration: float, stride: float) -> np.ndarray:
  """Start times of the 0.2 s windows (every `stride` s) that fit in the episode."""
  n = int(math.floor((duration - sensor_registry.WINDOW_SECONDS) / stride + 1e-6)) + 1
  return np.round(np.arange(n) * stride, 6)


def _texel_mm(shape: tuple[int, int]) -> float:
  """Texture raster resolution: fine enough for the render grid (and the physics grid)."""
  px = sim_optical.TAXIM_WIDTH_MM / shape[1]
  return float(np.clip(px, 0.06, PHYSICS_CELL_MM))


def pair_episode(episode_id: str, split: str, fold: str, pair: tuple[str, str],
                 obj: sim_objects.TactileObject, motion: str, duration: float, stride: float,
                 shape: tuple[int, int], seed) -> Episode:
  """A paired UMI grasp: `pair[0]` on one finger, `pair[1]` on the other, one grasp force."""
  rng = np.random.default_rng(seed)
  rate = max(sensor_registry.get(s).rate_hz for s in pair if not sensor_registry.get(s).is_optical)
  t = sim_motions.sample_times(duration, rate)
  tracks = [sim_motions.grasp_track(rng, motion, t)]
  tracks.append(sim_motions.mirror(tracks[0], rng))
  frames, stamps, refs = {}, {}, {}
  for i, (name, track) in enumerate(zip(pair, tracks)):
    if sensor_registry.get(name).is_optical and rate > OPTICAL_PHYSICS_HZ:
      track = track.every(int(round(rate / OPTICAL_PHYSICS_HZ)))  # 20 Hz frames need less
    pad, fscale = sensor_pad(name)
    surface = make_surface(obj.side(i), rng, track, pad, _texel_mm(shape))
    res = simulate_side(pad, surface, track, fscale, rng.uniform(0.92, 1.08))
    frames[name], stamps[name] = sensor_stream(name, shape, pad, surface, track, res, duration, rng)
    refs[name] = frames[name][0].copy()
  return Episode(episode_id=episode_id, split=split, fold=fold, sensors=tuple(pair), frames=frames,
                 timestamps=stamps, reference=refs, window_starts=window_starts(duration, stride),
                 object_id=obj.object_id, object_name=obj.name, motion=motion)


def single_episode(episode_id: str, sensor: str, obj: sim_objects.TactileObject, motion: str,
                   duration: float, stride: float, shape: tuple[int, int], seed) -> Episode:
  """An unlabelled single-sensor grasp (pretrain split), e.g. for adapting to `gelsight`."""
  rng = np.random.default_rng(seed)
  t = sim_motions.sample_times(duration, 100.0)
  track = sim_motions.grasp_track(rng, motion, t)
  pad, fscale = sensor_pad(sensor)
  surface = make_surface(obj.side(0), rng, track, pad, _texel_mm(shape))
  res = simulate_side(pad, surface, track, fscale, rng.uniform(0.92, 1.08))
  f, ts = sensor_stream(sensor, shape, pad, surface, track, res, duration, rng)
  return Episode(episode_id=episode_id, split="pretrain", fold="train", sensors=(sensor,),
                 frames={sensor: f}, timestamps={sensor: ts}, reference={sensor: f[0].copy()},
                 window_starts=window_starts(duration, stride), object_id=-1,
                 object_name=obj.name, motion=motion)


def rig_episode(episode_id: str, split: str, fold: str, sensor: str, probe: sim_objects.TactileObject,
                duration: float, stride: float, shape: tuple[int, int], seed,
                slip_params: slip_labels.SlipLabelParams | None = None) -> tuple[Episode, SideResult]:
  """A force-rig ("force") or slip-rig ("slip") episode of one sensor and one probe.

  Returns the episode and the exact contact result (for tests and statistics).
  """
  rng = np.random.default_rng(seed)
  t = sim_motions.sample_times(duration, WRENCH_RATE_HZ)
  pad, fscale = sensor_pad(sensor)
  if split == "slip":
    radius = {"sphere": 0.6 * probe.sides[0].r1_mm, "disk": probe.sides[0].r2_mm,
              "ring": probe.sides[0].r2_mm, "rod": 0.5 * probe.sides[0].r2_mm}.get(probe.sides[0].shape, 4.0)
    track = sim_motions.slip_rig_track(rng, t, pad_mm=(pad.width_mm, pad.height_mm), probe_radius_mm=radius)
  elif split == "force":
    track = sim_motions.force_rig_track(rng, t, pad_mm=(pad.width_mm, pad.height_mm))
  else:
    raise ValueError(f"episode {episode_id!r}: rig episodes are 'force' or 'slip', got {split!r}")
  surface = make_surface(probe.sides[0], rng, track, pad, _texel_mm(shape))
  res = simulate_side(pad, surface, track, fscale, rng.uniform(0.9, 1.1))
  f, ts = sensor_stream(sensor, shape, pad, surface, track, res, duration, rng)
  measured = res.wrench + rng.normal(0.0, 1.0, size=res.wrench.shape) * np.asarray(FT_NOISE)
  measured = measured.astype(np.float32)
  slip = None
  if split == "slip":
    slip = slip_labels.label_slip(measured, slip_params, where=f"episode {episode_id!r}")
  ep = Episode(episode_id=episode_id, split=split, fold=fold, sensors=(sensor,), frames={sensor: f},
               timestamps={sensor: ts}, reference={sensor: f[0].copy()},
               window_starts=window_starts(duration, stride), object_id=-1, object_name=probe.name,
               motion=track.motion if split == "slip" else "press", wrench=measured,
               wrench_timestamps=t.astype(np.float64), slip=slip)
  return ep, res
