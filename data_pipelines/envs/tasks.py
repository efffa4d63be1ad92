"""The closed-loop tasks: object distributions, success criteria, outcomes, privileged experts.

  * `Lift` ("lift", the paper's tofu): a rounded object of unknown mass, friction and crush
    force rests on a table between the open fingers; grasp it, lift it by 30 mm and hold it there
    for 1 s without letting it slip or crushing it. The crush force lies 1.8-3x above the least
    grip that holds the object, and that least grip spans ~40x over objects (0.2-8 N), so no fixed grip
    serves most of them (the best one, 1.8 N, lifts 40 %): the grip has to follow what the
    fingertips feel.
  * `Align` ("align", peg insertion): a 60 mm rod is already held by its grip collar (12 mm long,
    centre of mass at the grasp point) at an unknown in-grasp angle; turn the wrist to bring it to
    vertical and lower it 15 mm into a hole that admits it only within 3 degrees. Gravity pulls
    through the grasp point and the collar's contact patch lies whole on both pads whatever the
    angle, so the 6-D wrench carries no angle: only the orientation of the patch on the
    fingertips does.
Outcomes (`OUTCOMES`): success, slip (the object slid > 2 mm relative to the fingertips since
the grasp), crush (a grip force above the crush force), drop (the gripper, told to open, let the
object go in the air: it slid out or fell), jam (the rod
met the hole misaligned), timeout.

A task sees the environment's state (`env.GraspState`) and per-episode parameters, [E] arrays.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from data_pipelines.envs import gripper
from data_pipelines.sim import objects as sim_objects

OUTCOMES = ("running", "success", "slip", "crush", "drop", "jam", "timeout")
RUNNING, SUCCESS, SLIP, CRUSH, DROP, JAM, TIMEOUT = range(len(OUTCOMES))
SLIP_LIMIT_MM = 2.0
KINETIC_RATIO = 0.8  # mu_k / mu_s of every object


@dataclasses.dataclass(frozen=True)
class Draw:
  """One episode's object and starting state, drawn from the task's distribution.

  Attributes:
    sides: what fingertip 0 and fingertip 1 touch (HPT-sim object sides: macro shape, textures,
      stiffness N/mm^3, static friction against a reference gel).
    mass_kg, crush_n: the object's mass and the grip force that crushes it.
    width_mm: its thickness between the fingers (aperture at first touch).
    centre_mm: ((x, y), (x, y)) the contact's centre in each pad's frame; angle: (a0, a1) rad, the
      object's rotation about each pad normal (fingertip 1 sees the object mirrored).
    opening_mm, grip_n, wrist_mm: starting opening per side, grip force, wrist height.
    extras: task-specific privileged numbers (e.g. the rod's in-grasp angle).
  """

  sides: tuple[sim_objects.Side, sim_objects.Side]
  mass_kg: float
  crush_n: float
  width_mm: float
  centre_mm: tuple[tuple[float, float], tuple[float, float]]
  angle: tuple[float, float]
  opening_mm: float
  grip_n: float
  wrist_mm: float
  extras: dict


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
  return float(np.exp(rng.uniform(math.log(lo), math.log(hi))))


def _texture(rng: np.random.Generator) -> tuple[sim_objects.Texture, ...]:
  layers = [sim_objects.Texture("noise", _log_uniform(rng, 0.005, 0.04), float(rng.uniform(0.5, 1.5)))]
  if rng.random() < 0.5:
    layers.append(sim_objects.Texture("dimples", _log_uniform(rng, 0.02, 0.08), float(rng.uniform(1.0, 2.5))))
  return tuple(layers)


class Lift:
  """Grasp and lift an object of unknown mass and friction without slip or crush (the tofu)."""

  name = "lift"
  max_steps = 120                     # 6 s
  z_range = (0.0, 60.0)               # wrist height, mm above the grasp height (the table stops it)
  has_table = True
  lift_mm = 30.0
  hold_steps = 20                     # 1 s at 20 Hz
  mass_kg = (0.04, 0.5)               # log-uniform
  friction = (0.35, 1.1)              # uniform, static, against a reference gel
  stiffness = (0.3, 3.0)              # N/mm^3, log-uniform (soft tofu .. firm rubber)
  crush_ratio = (1.8, 3.0)            # crush force / least holding grip, uniform
  radius_x_mm = (25.0, 60.0)          # ellipsoidal contact face: radii along pad x and y
  radius_y_mm = (15.0, 35.0)
  width_mm = (30.0, 60.0)
  opening_mm = (2.0, 4.0)             # per side at the start
  preload_n = 0.15                    # the expert's first squeeze, below every crush force
  success = (f"lifted >= {lift_mm:g} mm above the table and held there for {hold_steps / gripper.CONTROL_HZ:g} s "
             f"({hold_steps} control steps) with the object's slide relative to the fingertips < {SLIP_LIMIT_MM:g} "
             f"mm and a peak grip force below the object's crush force")

  def sample(self, rng: np.random.Generator, friction_scales: tuple[float, float]) -> Draw:
    mass = _log_uniform(rng, *self.mass_kg)
    mu = float(rng.uniform(*self.friction))
    stiffness = _log_uniform(rng, *self.stiffness)
    holding = mass * (gripper.G + gripper.WRIST_ACCEL_MM_S2 / 1000) / (mu * sum(friction_scales))
    crush = holding * float(rng.uniform(*self.crush_ratio))
    rx, ry = float(rng.uniform(*self.radius_x_mm)), float(rng.uniform(*self.radius_y_mm))
    sides = tuple(sim_objects.Side("ellipsoid", rx, ry, _texture(rng), stiffness=stiffness, friction=mu,
                                   kinetic_ratio=KINETIC_RATIO) for _ in range(2))
    cx, cy = rng.uniform(-1.0, 1.0, size=2)
    psi = float(rng.uniform(-0.2, 0.2))
    return Draw(sides=sides, mass_kg=mass, crush_n=crush, width_mm=float(rng.uniform(*self.width_mm)),
                centre_mm=((cx, cy), (-cx, cy)), angle=(psi, math.pi - psi),
                opening_mm=float(rng.uniform(*self.opening_mm)), grip_n=0.0, wrist_mm=0.0,
                extras={"holding_n": holding})

  def progress(self, st, par) -> np.ndarray:
    """[E] outcome codes from this control step's end state (RUNNING where nothing happened)."""
    up = (st.obj_z >= self.lift_mm) & (st.grip > 0)
    st.held_steps = np.where(up, st.held_steps + 1, 0)
    return np.where(st.held_steps >= self.hold_steps, SUCCESS, RUNNING)

  def expert(self, st, par) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grip N, wrist height mm, wrist angle rad) [E]: grip follows the load (privileged mu, m).

    Squeeze lightly, then raise the wrist slowly while the grip keeps the load at <= 70 % of
    what friction can carry (load / (sum mu N)), looking 0.15 s ahead; once the object is off the
    table, lift faster to 8 mm above the success height and hold.
    """
    mu_sum = par.mu[0] + par.mu[1]
    full_load = par.mass * (gripper.G + gripper.WRIST_ACCEL_MM_S2 / 1000)
    ahead = gripper.FLEXURE_N_MM * 15.0 * 0.15
    need = np.minimum(full_load, st.load + ahead) / (0.7 * mu_sum)
    grip = np.minimum(np.maximum(self.preload_n, need), 0.85 * par.crush)
    gripped = (st.opening <= 0) & (st.grip >= 0.9 * self.preload_n)
    rate = np.where(st.on_table, 15.0, 40.0) / gripper.CONTROL_HZ
    rise = gripped & (st.obj_z < self.lift_mm + 8.0)
    z = np.where(rise, np.minimum(st.z_target + rate, self.z_range[1]), st.z_target)
    return grip, z, np.zeros_like(grip)


class Align:
  """Turn a rod held at an unknown in-grasp angle to vertical, then insert it (peg in hole)."""

  name = "align"
  max_steps = 80                      # 4 s
  z_range = (-30.0, 60.0)             # height of the rod's tip above the hole's entrance (rod vertical)
  has_table = False
  rod_radius_mm = (3.0, 5.0)
  rod_length_mm = 60.0
  collar_mm = 12.0                    # the fingers hold the rod by a collar that stays on both pads at any angle
  mass_kg = (0.03, 0.1)
  friction = (0.5, 1.0)
  stiffness = (5.0, 30.0)             # N/mm^3, log-uniform (rubber-coated .. hard plastic)
  angle_deg = 20.0                    # in-grasp angle uniform in +-20 degrees
  tolerance_deg = 3.0
  insert_mm = 15.0
  start_mm = 40.0
  grip_n = 3.0
  crush_n = 50.0                      # rigid: beyond the gripper's 15 N
  success = (f"the rod's tip {insert_mm:g} mm deep in the hole; the hole admits the rod only while it is within "
             f"{tolerance_deg:g} deg of vertical (a tip reaching the entrance, or a rod turned inside, beyond "
             f"that is a jam), with its slide relative to the fingertips < {SLIP_LIMIT_MM:g} mm")

  def sample(self, rng: np.random.Generator, friction_scales: tuple[float, float]) -> Draw:
    del friction_scales
    radius = float(rng.uniform(*self.rod_radius_mm))
    stiffness = _log_uniform(rng, *self.stiffness)
    mu = float(rng.uniform(*self.friction))
    theta = math.radians(float(rng.uniform(-self.angle_deg, self.angle_deg)))
    sides = tuple(sim_objects.Side("rod", radius, self.collar_mm, _texture(rng), stiffness=stiffness,
                                   friction=mu, kinetic_ratio=KINETIC_RATIO) for _ in range(2))
    # "rod" lies along the object's x: angle pi/2 - theta puts it at theta from pad 0's y (down)
    return Draw(sides=sides, mass_kg=_log_uniform(rng, *self.mass_kg), crush_n=self.crush_n,
                width_mm=2 * radius, centre_mm=((0.0, 0.0), (0.0, 0.0)),
                angle=(math.pi / 2 - theta, math.pi / 2 + theta), opening_mm=0.0, grip_n=self.grip_n,
                wrist_mm=self.start_mm, extras={"theta": theta})

  def misalignment(self, st, par) -> np.ndarray:
    """[E] the rod's angle from vertical, rad."""
    return par.theta + st.wrist_angle

  def tip_height(self, st, par) -> np.ndarray:
    """[E] the rod tip's height above the hole's entrance, mm (a tilted rod's tip rides higher)."""
    return st.obj_z + self.rod_length_mm / 2 * (1 - np.cos(self.misalignment(st, par)))

  def progress(self, st, par) -> np.ndarray:
    tip = self.tip_height(st, par)
    off = np.abs(self.misalignment(st, par)) > math.radians(self.tolerance_deg)
    return np.where((tip <= 0) & off, JAM, np.where(tip <= -self.insert_mm, SUCCESS, RUNNING))

  def expert(self, st, par) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn by minus the (privileged) in-grasp angle, then lower the rod at 40 mm/s."""
    grip = np.full(st.grip.shape, self.grip_n)
    aligned = np.abs(self.misalignment(st, par)) < math.radians(0.3)
    z = np.where(aligned, np.maximum(st.z_target - 40.0 / gripper.CONTROL_HZ, -25.0), st.z_target)
    return grip, z, -par.theta


TASKS_BY_NAME = {t.name: t for t in (Lift(), Align())}
TASKS = tuple(TASKS_BY_NAME)
