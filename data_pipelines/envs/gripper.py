"""The robot: a force-controlled parallel gripper on a wrist that moves up and down and turns.

Actions (all in [-1, 1], one row per episode) are targets, as ACT predicts them:
  0  grip force per finger: 15 N * ((a + 1) / 2)^2 (finer steps at light grips; below 0.02 N the
     gripper opens);
  1  wrist height, mapped linearly onto the task's range (mm);
  2  wrist angle about the grasp axis, +-30 degrees (rad).
The wrist is position controlled (stiff; qpos reads it exactly): it tracks its targets with a
proportional gain, a speed and an acceleration limit. The fingers close at a fixed speed until
they touch, then a force servo (first-order lag, rate limit) drives the normal force to the target.
Between the wrist and the fingertips sits the fingers' vertical flexure (0.4 N/mm for both
fingers together, unmeasured): a held load deflects it, which spreads the load transfer of a lift
over millimetres of wrist travel.
"""

from __future__ import annotations

import math

import numpy as np

G = 9.81                    # m/s^2
CONTROL_HZ = 20.0
GRIP_MAX_N = 15.0
GRIP_OPEN_N = 0.02          # a target below this opens the gripper
GRIP_TAU_S = 0.04           # force servo time constant
GRIP_RATE_N_S = 40.0        # force servo slew limit
CLOSE_SPEED_MM_S = 40.0     # finger speed while not touching (each finger)
OPEN_MAX_MM = 6.0           # widest opening per side beyond the object
WRIST_GAIN = 20.0           # 1/s
WRIST_SPEED_MM_S = 50.0
WRIST_ACCEL_MM_S2 = 400.0   # 0.4 m/s^2: the most a held object must be accelerated
TURN_GAIN = 10.0            # 1/s
TURN_RATE = math.radians(90.0)
ANGLE_RANGE = math.radians(30.0)
FLEXURE_N_MM = 0.4          # vertical stiffness between wrist and fingertips
ACTION_NAMES = ("grip_force", "wrist_height", "wrist_angle")
QPOS_NAMES = ("aperture_mm", "wrist_height_mm", "wrist_angle_rad")


def targets(actions: np.ndarray, z_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(grip force N, wrist height mm, wrist angle rad) [E] from actions [E, 3] (clipped to [-1, 1])."""
  a = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
  lo, hi = z_range
  return GRIP_MAX_N * ((a[:, 0] + 1) / 2) ** 2, lo + (a[:, 1] + 1) / 2 * (hi - lo), a[:, 2] * ANGLE_RANGE


def actions(grip_n: np.ndarray, z_mm: np.ndarray, angle: np.ndarray, z_range: tuple[float, float]) -> np.ndarray:
  """float32 [E, 3] actions for targets (the inverse of `targets`)."""
  lo, hi = z_range
  a0 = 2 * np.sqrt(np.clip(grip_n, 0, GRIP_MAX_N) / GRIP_MAX_N) - 1
  a1 = 2 * (np.clip(z_mm, lo, hi) - lo) / (hi - lo) - 1
  a2 = np.clip(angle / ANGLE_RANGE, -1, 1)
  return np.stack([a0, a1, a2], -1).astype(np.float32)


def wrist_step(z, v, target, dt: float):
  """(height, velocity, acceleration) [E] after one physics step of the wrist's height servo."""
  want = np.clip(WRIST_GAIN * (target - z), -WRIST_SPEED_MM_S, WRIST_SPEED_MM_S)
  dv = np.clip(want - v, -WRIST_ACCEL_MM_S2 * dt, WRIST_ACCEL_MM_S2 * dt)
  v = v + dv
  return z + v * dt, v, dv / dt


def turn_step(angle, target, dt: float):
  """Wrist angle [E] after one physics step of its servo."""
  return angle + np.clip(TURN_GAIN * (target - angle), -TURN_RATE, TURN_RATE) * dt


def grip_step(grip, opening, target, dt: float):
  """(normal force N, opening per side mm) [E] after one physics step of the fingers.

  Open fingers move at `CLOSE_SPEED_MM_S` towards (target above `GRIP_OPEN_N`) or away from the
  object; touching fingers servo the force, and open once it has fallen to zero.
  """
  closing = target > GRIP_OPEN_N
  free = grip <= 0
  opening = np.where(free & closing, np.maximum(opening - CLOSE_SPEED_MM_S * dt, 0.0), opening)
  opening = np.where(free & ~closing, np.minimum(opening + CLOSE_SPEED_MM_S * dt, OPEN_MAX_MM), opening)
  want = np.where(closing & (opening <= 0), target, 0.0)
  dn = np.clip((want - grip) * (1 - math.exp(-dt / GRIP_TAU_S)), -GRIP_RATE_N_S * dt, GRIP_RATE_N_S * dt)
  grip = np.maximum(grip + dn, 0.0)
  grip = np.where(~closing & (grip < 1e-3), 0.0, grip)
  return grip, opening
