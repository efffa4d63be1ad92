"""HPT-sim motions: press, twist and slide as time tracks of force and object pose.

A `Track` says, at each physics time step, how hard the object is pushed onto one sensor (a
normal-force target, turned into an indentation depth by the contact model) and where the
object is: the macro shape's centre, the material (texture) origin and the in-plane angle, all
in that sensor's frame. Three families:
  * UMI-style grasps (`grasp_track`): two sensors on opposite fingers squeeze the object with one
    grasp force; `mirror` gives the opposite finger's view (x mirrored, rotations reversed).
  * the force rig (`force_rig_track`): a probe presses, shears and twists with random keyframes.
  * the slip rig (`slip_rig_track`): press, a static hold, then a slide across the sensor.
Every track starts with a contact-free lead-in (the object is lifted by `LIFT_MM`), so the first
frames of every episode are a valid non-contact reference.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

LIFT_MM = 1.0  # how far the object is held off the gel before contact (depth = -LIFT_MM)
MOTIONS = ("press", "twist", "slide")


@dataclasses.dataclass
class Track:
  """Force and pose of an object against one sensor, sampled at the physics times.

  Attributes:
    t: [T] seconds.
    force: [T] commanded normal force, N (0 before contact).
    center: [T, 2] macro-shape centre in the sensor frame, mm.
    material: [T, 2] material (texture) origin in the sensor frame, mm.
    angle: [T] rotation of the object about the sensor normal, rad.
    contact_start: time (s) of first contact; before it the object is lifted off the gel.
    motion: "press" | "twist" | "slide".
  """

  t: np.ndarray
  force: np.ndarray
  center: np.ndarray
  material: np.ndarray
  angle: np.ndarray
  contact_start: float
  motion: str

  def pose_at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(center [F, 2], material [F, 2], angle [F]) linearly interpolated at `times`."""
    def interp(v):
      return np.stack([np.interp(times, self.t, v[:, i]) for i in range(v.shape[1])], axis=-1)
    return interp(self.center), interp(self.material), np.interp(times, self.t, self.angle)

  def every(self, n: int) -> "Track":
    """The track at every n-th step (a coarser physics rate)."""
    return Track(self.t[::n], self.force[::n], self.center[::n], self.material[::n], self.angle[::n],
                 self.contact_start, self.motion)

  def step_index(self, times: np.ndarray) -> np.ndarray:
    """Index of the physics step nearest to each of `times`."""
    return np.clip(np.round(np.interp(times, self.t, np.arange(len(self.t)))).astype(int), 0, len(self.t) - 1)


def sample_times(duration_s: float, rate_hz: float) -> np.ndarray:
  """Sample times (k + 0.5) / rate: mid-exposure stamps, never on a 0.05 s window boundary."""
  return (np.arange(int(round(duration_s * rate_hz))) + 0.5) / rate_hz


def smooth_step(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
  """0 before t0, 1 after t1, a cosine ramp in between."""
  x = np.clip((t - t0) / max(t1 - t0, 1e-6), 0.0, 1.0)
  return 0.5 - 0.5 * np.cos(np.pi * x)


def smooth_noise(rng: np.random.Generator, t: np.ndarray, max_hz: float, n: int = 6) -> np.ndarray:
  """Band-limited zero-mean noise of unit std (sum of random sinusoids up to max_hz)."""
  out = np.zeros_like(t)
  for _ in range(n):
    out += np.sin(2 * np.pi * rng.uniform(0.2, max_hz) * t + rng.uniform(0, 2 * np.pi))
  return out * math.sqrt(2.0 / n)


def keyframes(t: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
  """Cosine-eased interpolation through (times, values) keyframes; values [K] or [K, D]."""
  values = np.asarray(values, np.float64)
  idx = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
  x = np.clip((t - times[idx]) / np.maximum(times[idx + 1] - times[idx], 1e-6), 0.0, 1.0)
  w = 0.5 - 0.5 * np.cos(np.pi * x)
  if values.ndim == 2:
    w = w[:, None]
  return values[idx] * (1 - w) + values[idx + 1] * w


def _unit(angle: float) -> np.ndarray:
  return np.array([math.cos(angle), math.sin(angle)])


def grasp_track(rng: np.random.Generator, motion: str, t: np.ndarray, *, max_force: float = 25.0,
                offset_mm: float = 3.0) -> Track:
  """A UMI grasp of an object by two fingers, in the first finger's sensor frame.

  Randomised: lead-in (non-contact) length, closing speed, grasp force, where on the pad the
  object lands and its orientation, and the motion's depth / speed / direction / duration:
    press: 1-3 squeezes on top of the holding force;
    twist: the object turns about the grasp axis by 5-30 degrees and back (or not back);
    slide: the fingers slide along the object at 3-25 mm/s for 3-15 mm; the macro shape moves
      with a random fraction of the material (0: sliding along a big curved surface, 1: the
      whole object translates across the pad).
  """
  if motion not in MOTIONS:
    raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
  duration = float(t[-1] + (t[1] - t[0]) / 2)
  t_contact = rng.uniform(0.15, max(0.16, min(0.3, 0.2 * duration)))
  t_closed = t_contact + rng.uniform(0.1, max(0.12, min(0.4, 0.25 * duration)))
  hold = float(np.exp(rng.uniform(math.log(1.5), math.log(max_force))))
  force = hold * smooth_step(t, t_contact, t_closed)
  force *= 1.0 + 0.06 * smooth_noise(rng, t, 8.0)  # hand tremor
  center0 = rng.uniform(-offset_mm, offset_mm, size=2)
  angle0 = rng.uniform(-np.pi, np.pi)
  jitter = 0.03 * np.stack([smooth_noise(rng, t, 5.0), smooth_noise(rng, t, 5.0)], -1)
  material = np.broadcast_to(center0, (len(t), 2)) + jitter
  center = material.copy()
  angle = np.full_like(t, angle0)
  start = rng.uniform(t_closed, max(t_closed + 0.05, 0.45 * duration))
  if motion == "press":
    for _ in range(int(rng.integers(1, 4))):
      t0 = rng.uniform(t_closed, max(t_closed, duration - 0.3))
      width = rng.uniform(0.15, 0.6)
      force += hold * rng.uniform(0.3, 1.5) * np.sin(np.pi * np.clip((t - t0) / width, 0, 1)) ** 2
  elif motion == "twist":
    amount = math.radians(rng.uniform(5, 30)) * rng.choice([-1, 1])
    t1 = start + rng.uniform(0.3, 1.2)
    back = rng.random() < 0.5
    profile = smooth_step(t, start, t1)
    if back:
      profile -= smooth_step(t, t1 + rng.uniform(0.0, 0.3), t1 + rng.uniform(0.5, 1.2))
    angle = angle0 + amount * profile
  else:  # slide
    direction = _unit(rng.uniform(0, 2 * np.pi))
    speed, dist = rng.uniform(3, 25), rng.uniform(3, 15)
    travel = np.clip((t - start) * speed, 0, dist)
    travel = dist * smooth_step(travel, 0, dist)
    material = material + travel[:, None] * direction
    center = center + rng.uniform(0, 1) * travel[:, None] * direction
  if rng.random() < 0.4 and duration - start > 0.8:  # let go before the end of the episode
    t_open = rng.uniform(max(start + 0.3, duration - 0.6), duration - 0.05)
    force *= 1 - smooth_step(t, t_open, t_open + rng.uniform(0.05, 0.2))
  force = np.where(t < t_contact, 0.0, np.maximum(force, 0.0))
  return Track(t, force.astype(np.float32), center, material, angle, float(t_contact), motion)


def mirror(track: Track, rng: np.random.Generator, offset_mm: float = 3.0) -> Track:
  """The opposite finger's view of a grasp: x mirrored, rotations reversed, its own contact spot.

  The grasp force is shared (action = reaction); the object's motion relative to the two
  fingers is the same rigid motion seen through a mirror.
  """
  flip = np.array([-1.0, 1.0])
  shift = rng.uniform(-offset_mm, offset_mm, size=2) - track.center[0] * flip
  return Track(track.t, track.force, track.center * flip + shift, track.material * flip + shift,
               -track.angle, track.contact_start, track.motion)


def _lead_in(rng: np.random.Generator) -> float:
  """Contact start of a rig episode: after the first 2 optical frames (the paper's reference)."""
  return float(rng.uniform(0.11, 0.16))


def force_rig_track(rng: np.random.Generator, t: np.ndarray, *, max_force: float = 40.0,
                    max_shear_mm: float = 0.8, pad_mm: tuple[float, float] = (18.0, 14.0)) -> Track:
  """A 4-s force-rig episode: the probe presses, shears and twists through random keyframes.

  Keyframes every 0.3-0.8 s set a normal force (0.5-40 N), a tangential offset of the probe
  (up to `max_shear_mm`, mostly within the stick range, sometimes beyond it) and a small twist.
  """
  duration = float(t[-1] + (t[1] - t[0]) / 2)
  t_contact = _lead_in(rng)
  times = [t_contact, t_contact + rng.uniform(0.2, 0.5)]
  while times[-1] < duration:
    times.append(times[-1] + rng.uniform(0.3, 0.8))
  times = np.array(times)
  k = len(times)
  forces = np.concatenate([[0.0], np.exp(rng.uniform(math.log(0.5), math.log(max_force), size=k - 1))])
  shear_mag = max_shear_mm * rng.uniform(0, 1, size=k) ** 1.5
  shear_dir = rng.uniform(0, 2 * np.pi, size=k)
  offsets = np.stack([np.cos(shear_dir), np.sin(shear_dir)], -1) * shear_mag[:, None]
  offsets[:2] = 0.0
  twists = np.concatenate([[0.0, 0.0], np.radians(rng.uniform(-4, 4, size=k - 2))])
  if rng.random() < 0.3:  # unload at the end
    forces[-1] = 0.0
  force = keyframes(t, times, forces)
  center0 = np.array([rng.uniform(-0.25, 0.25) * pad_mm[0], rng.uniform(-0.25, 0.25) * pad_mm[1]])
  center = center0 + keyframes(t, times, offsets)
  angle = rng.uniform(-np.pi, np.pi) + keyframes(t, times, twists)
  force = np.where(t < t_contact, 0.0, np.maximum(force, 0.0))
  return Track(t, force.astype(np.float32), center, center.copy(), angle, t_contact, "press")


def slip_rig_track(rng: np.random.Generator, t: np.ndarray, *, pad_mm: tuple[float, float],
                   probe_radius_mm: float, max_force: float = 25.0) -> Track:
  """A 4-s slip-rig episode: press, hold still, then slide the probe across the sensor.

  The hold ends at 0.4-0.65 s, so with the lead-in and the loading about 10-16 % of the episode
  is static; the slide then runs to the end (20 % of episodes reverse once), at a speed that
  keeps the probe on the pad. This mirrors the paper's mostly-slide class balance.
  """
  t_contact = _lead_in(rng)
  t_loaded = t_contact + rng.uniform(0.12, 0.25)
  t_slide = rng.uniform(max(0.4, t_loaded + 0.08), 0.65)
  normal = float(np.exp(rng.uniform(math.log(2.0), math.log(max_force))))
  force = normal * smooth_step(t, t_contact, t_loaded) * (1 + 0.03 * smooth_noise(rng, t, 3.0))
  # Slide along a direction that fits: through the centre, across the longer free span.
  direction = _unit(rng.uniform(-0.35, 0.35) + (0.0 if rng.random() < 0.6 else np.pi / 2))
  direction *= rng.choice([-1, 1])
  room = np.abs(direction) @ (np.array(pad_mm) / 2 - probe_radius_mm - 0.8)
  length = max(1.5, 2 * room * rng.uniform(0.6, 0.95))
  reverse = rng.random() < 0.2
  s = smooth_step(t, t_slide, t_slide + 0.08)  # gentle start, then constant speed
  progress = np.cumsum(s) / max(np.sum(s), 1e-6)  # 0 -> 1 at constant speed after the start
  if reverse:
    turn = rng.uniform(0.45, 0.75)
    progress = np.where(progress < turn, progress / turn, 1 - (progress - turn) / (1 - turn) * 0.6)
  path = (progress - 0.5)[:, None] * length * direction
  center = path - path[0] + (-0.5 * length * direction)
  center = center + rng.uniform(-1, 1, size=2) * 0.5
  angle = np.full_like(t, rng.uniform(-np.pi, np.pi))
  force = np.where(t < t_contact, 0.0, np.maximum(force, 0.0))
  return Track(t, force.astype(np.float32), center, center.copy(), angle, t_contact, "slide")
