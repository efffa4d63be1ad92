"""HPT-sim contact mechanics: gel indentation, pressure, Coulomb traction (brush model), wrench.

The gel (or taxel skin) is a grid of cells on the sensor's pad. Normal contact is a Winkler
foundation: each cell's pressure is proportional to its local penetration, with the gel's and
the object's moduli in series, so a soft object (sponge) spreads the load and is itself
flattened. Tangential contact is the brush model of rolling/sliding contact: every contact cell
carries a bristle (the gel surface's tangential displacement) that follows the object's surface
while it sticks; its traction is k_t * stretch, capped by Coulomb's law |q| <= mu * p. Because
the cap is proportional to the local pressure, cells at the contact edge (low pressure) slip
first: stick, partial slip from the edge, and gross slip when every cell slips, at which point the
total traction equals mu * N.

Units: mm, N, N/mm^2 (MPa) for pressure and traction, N/mm^3 for foundation moduli, N*m for
torques. Frame: x along image columns, y along image rows, z = x cross y, pointing out of the
sensing surface towards the object. The wrench is the force the object exerts on the sensor:
pressing gives fz < 0 (fz = -N).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Pad:
  """A sensor's contact surface.

  Attributes:
    width_mm, height_mm: extent along x (columns) and y (rows).
    cell_mm: grid cell side.
    normal_stiffness: gel Winkler modulus, N/mm^3 (pressure per mm of indentation).
    shear_stiffness: tangential bristle modulus, N/mm^3 (traction per mm of surface stretch).
    dome_mm: [ny, nx] how far the surface recedes from its highest point (0 = flat), or None.
  """

  width_mm: float
  height_mm: float
  cell_mm: float
  normal_stiffness: float
  shear_stiffness: float
  dome_mm: np.ndarray | None = None

  @property
  def shape(self) -> tuple[int, int]:
    return (int(round(self.height_mm / self.cell_mm)), int(round(self.width_mm / self.cell_mm)))

  @property
  def cell_area(self) -> float:
    ny, nx = self.shape
    return (self.width_mm / nx) * (self.height_mm / ny)

  def grid(self) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) [ny, nx] cell centres in mm, origin at the pad centre."""
    return grid(self.shape, self.width_mm, self.height_mm)

  def dome(self) -> np.ndarray:
    return np.zeros(self.shape, np.float32) if self.dome_mm is None else self.dome_mm


def grid(shape: tuple[int, int], width_mm: float, height_mm: float) -> tuple[np.ndarray, np.ndarray]:
  """Cell / pixel centres [H, W] (x, y) in mm of a W x H raster covering the pad."""
  ny, nx = shape
  xs = ((np.arange(nx) + 0.5) / nx - 0.5) * width_mm
  ys = ((np.arange(ny) + 0.5) / ny - 0.5) * height_mm
  x, y = np.meshgrid(xs, ys, indexing="xy")
  return x.astype(np.float32), y.astype(np.float32)


def series_stiffness(gel: float, obj: float) -> tuple[float, float]:
  """(effective modulus, gel's share of the penetration) for gel and object springs in series."""
  return gel * obj / (gel + obj), obj / (gel + obj)


def penetration(gap_mm: np.ndarray, depth_mm: np.ndarray | float) -> np.ndarray:
  """Total penetration max(0, depth - gap), mm; gap is the object's height above the gel surface."""
  return np.maximum(np.asarray(depth_mm, np.float32)[..., None, None] - gap_mm, 0.0)


def normal_force(gap_mm: np.ndarray, depth_mm, stiffness: float, cell_area: float) -> np.ndarray:
  """Total normal force (N) for a gap field [..., ny, nx] pushed to `depth_mm` [...]."""
  return penetration(gap_mm, depth_mm).sum(axis=(-2, -1)) * stiffness * cell_area


def depth_for_force(gap_mm: np.ndarray, forces_n: np.ndarray, stiffness: float, cell_area: float,
                    max_depth_mm: float = 4.0) -> np.ndarray:
  """Depths (mm) at which the object, with this gap field [ny, nx], is pushed with `forces_n`.

  N(depth) is increasing and piecewise quadratic; it is tabulated and inverted by interpolation.
  Forces beyond what `max_depth_mm` gives are clipped there (the gel bottoms out).
  """
  depths = np.concatenate([[0.0], np.geomspace(1e-4, max_depth_mm, 160)]).astype(np.float32)
  table = normal_force(gap_mm, depths, stiffness, cell_area)
  table = np.maximum.accumulate(table + np.arange(len(table)) * 1e-9)  # strictly increasing
  return np.interp(np.asarray(forces_n, np.float64), table, depths).astype(np.float32)


class Brush:
  """Coulomb friction field of the brush model, stepped in time.

  State: `stretch` [..., 2] mm, the gel surface's tangential displacement under each cell, and
  `slipping` [...] bool. A slipping cell is held at the kinetic limit, a sticking one at the
  static limit, so gross slip starts at mu_s * N and drops to mu_k * N once sliding.
  """

  def __init__(self, shape: tuple[int, ...], shear_stiffness: float, mu_static: float, mu_kinetic: float):
    self.k_t = float(shear_stiffness)
    self.mu_s, self.mu_k = float(mu_static), float(mu_kinetic)
    self._sx = np.zeros(shape, np.float32)
    self._sy = np.zeros(shape, np.float32)
    self.slipping = np.zeros(shape, bool)

  @property
  def stretch(self) -> np.ndarray:
    """[..., 2] gel surface tangential displacement, mm."""
    return np.stack([self._sx, self._sy], axis=-1)

  @property
  def stretch_xy(self) -> tuple[np.ndarray, np.ndarray]:
    return self._sx, self._sy

  def step(self, pressure: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """Advances one step; returns the traction field [..., 2] (N/mm^2).

    Args:
      pressure: [...] contact pressure after the step, N/mm^2 (0 = no contact).
      displacement: [..., 2] how far the object's surface above each cell moved this step, mm.
    """
    self.step_xy(pressure, displacement[..., 0], displacement[..., 1])
    return self.stretch * self.k_t

  def step_xy(self, pressure: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> None:
    """`step` on split x / y arrays, without building the traction (the inner loop)."""
    touching = pressure > 0
    tx = (self._sx + dx) * touching  # a cell that loses contact relaxes
    ty = (self._sy + dy) * touching
    mag2 = tx * tx + ty * ty
    # Coulomb: |k_t * stretch| <= mu * p, i.e. |stretch| <= mu * p / k_t.
    limit = np.where(self.slipping, self.mu_k / self.k_t, self.mu_s / self.k_t) * pressure
    slip = mag2 > limit * limit
    scale = np.where(slip, limit / np.sqrt(np.maximum(mag2, 1e-30)), 1.0).astype(np.float32)
    self._sx, self._sy = tx * scale, ty * scale
    self.slipping = slip


def wrench(pressure: np.ndarray, traction: np.ndarray, x: np.ndarray, y: np.ndarray,
           cell_area: float) -> np.ndarray:
  """6-D wrench [..., 6] (fx, fy, fz N; tx, ty, tz N*m) the object exerts on the sensor.

  Args:
    pressure: [..., ny, nx] N/mm^2; traction: [..., ny, nx, 2] N/mm^2; x, y: [ny, nx] mm.
  """
  fx = traction[..., 0].sum((-2, -1)) * cell_area
  fy = traction[..., 1].sum((-2, -1)) * cell_area
  fz = -pressure.sum((-2, -1)) * cell_area  # pressing pushes the sensor along -z
  # tau = r x f with r = (x, y, 0) mm, f = (qx, qy, -p) dA; / 1000 for N*m.
  tx = -(y * pressure).sum((-2, -1)) * cell_area / 1000
  ty = (x * pressure).sum((-2, -1)) * cell_area / 1000
  tz = (x * traction[..., 1] - y * traction[..., 0]).sum((-2, -1)) * cell_area / 1000
  return np.stack([fx, fy, fz, tx, ty, tz], axis=-1).astype(np.float32)


def rigid_displacement(x: np.ndarray, y: np.ndarray, c0: np.ndarray, a0, c1: np.ndarray,
                       a1) -> tuple[np.ndarray, np.ndarray]:
  """(dx, dy) displacement of material points at (x, y) [c] when the material frame moves from
  (origin c0, angle a0) to (c1, a1); c0, c1 may be [T, 2] and a0, a1 [T], giving [T, c]."""
  c0, c1 = np.asarray(c0, np.float64), np.asarray(c1, np.float64)
  da = np.asarray(a1, np.float64) - np.asarray(a0, np.float64)
  cs, sn = np.cos(da)[..., None], np.sin(da)[..., None]
  rx, ry = x - c0[..., 0, None], y - c0[..., 1, None]
  dx = c1[..., 0, None] + cs * rx - sn * ry - x
  dy = c1[..., 1, None] + sn * rx + cs * ry - y
  return dx.astype(np.float32), dy.astype(np.float32)
