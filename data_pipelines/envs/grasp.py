"""Batched grasp mechanics: HPT-sim's contact model for many episodes at once.

Fields live on a fingertip's physics cells as [cells, envs] arrays (`_CxE`), one column per
episode, and every sum over cells is accumulated cell by cell (`cell_sum`): an episode's numbers
are bit for bit the same whichever episodes share its batch, and however many.

  * normal contact (`depths_for_force`): the Winkler foundation of `data_pipelines.sim.contact`,
    pressure = k_eff * max(0, depth - gap), with the depth at which the pad carries the grip
    force N found exactly from the sorted gaps (N(depth) is piecewise linear);
  * friction (`brush_step`): `sim.contact.Brush.step_xy`, cell by cell, with per-episode Coulomb
    limits (stretch <= mu * p / k_t): the cells at the low-pressure rim of the patch reach their
    limit first (incipient slip), gross slip when every cell slips (the total traction is then
    between mu_k N and mu_s N: rim cells that already slide hold only their kinetic limit);
  * the load balance (`Patch`, `solve_slide`): the object is rigid and both fingertips move
    together, so one slide s (mm, the object's displacement relative to the fingertips along
    the load direction) is solved such that the brush traction of both pads (their cells
    stacked in one `Patch`) balances the load;
  * `wrench`: `sim.contact.wrench` on [cells, envs] fields.
Units: mm, N, N/mm^2 (pressure, traction), N/mm^3 (moduli), N*m (torques); pad frames as
`sim.contact` (x along image columns, y along rows, z out of the pad towards the object).
"""

from __future__ import annotations

import dataclasses

import numpy as np

SOLVE_ITERATIONS = 12  # most safeguarded Newton steps of `solve_slide` (it takes 2-3, at most 6 seen)
TOLERANCE_N = 1e-9     # force residual at which `solve_slide` stops


def cell_sum(x_CxE: np.ndarray) -> np.ndarray:
  """Sum over cells (axis 0), accumulated in cell order for every episode.

  Over two or more columns numpy adds row after row (sequential per column), but a lone column
  it sums pairwise, so an episode run alone would differ in the last bits from the same episode
  inside a batch; a lone column goes through `cumsum`, which is sequential.
  """
  if x_CxE.ndim == 2 and x_CxE.shape[1] == 1:
    return np.cumsum(x_CxE, axis=0)[-1]
  return x_CxE.sum(axis=0)


@dataclasses.dataclass
class SortedGaps:
  """A gap field [C, E] sorted per episode, with what `depths_for_force` needs."""

  gaps: np.ndarray       # [C, E] ascending
  cumulative: np.ndarray  # [C, E] running sums of `gaps`
  load_at: np.ndarray     # [C, E] N / (k_eff * cell area) when the depth equals gaps[j]


def sort_gaps(gap_CxE: np.ndarray) -> SortedGaps:
  gaps = np.sort(gap_CxE, axis=0)
  cumulative = np.cumsum(gaps, axis=0)
  load_at = np.arange(1, len(gaps) + 1)[:, None] * gaps - cumulative
  return SortedGaps(gaps, cumulative, load_at)


def depths_for_force(sorted_gaps: SortedGaps, force_SxE: np.ndarray, stiffness_E: np.ndarray, cell_area: float,
                     max_depth_mm: float = 4.0) -> np.ndarray:
  """[S, E] depths (mm) at which the pad carries the normal forces `force_SxE` (N); -inf where 0.

  With the gaps sorted, N(depth) = k A sum_{i<n} (depth - gap_i) over the n touching cells, so
  the depth is (N / (k A) + sum_{i<n} gap_i) / n for the n whose breakpoint brackets N. Depths
  beyond `max_depth_mm` past first touch are clipped (the gel bottoms out, as sim.contact).
  """
  target = force_SxE / (stiffness_E * cell_area)
  n = np.maximum((sorted_gaps.load_at[:, None, :] < target[None]).sum(0), 1)   # [S, E]
  columns = np.broadcast_to(np.arange(target.shape[1]), n.shape)
  depth = (target + sorted_gaps.cumulative[n - 1, columns]) / n
  depth = np.minimum(depth, sorted_gaps.gaps[0][None] + max_depth_mm)
  return np.where(force_SxE > 0, depth, -np.inf)


def brush_step(sx, sy, slipping, limit_static, touching, dx, dy, kinetic_ratio: float):
  """`sim.contact.Brush.step_xy` with per-cell limits: (stretch x, stretch y, slipping) after a step.

  Args:
    sx, sy: [C, E] gel surface stretch before the step, mm; slipping: [C, E] bool, likewise.
    limit_static: [C, E] static stretch limit mu_s * p / k_t, mm (0 where there is no contact).
    touching: [C, E] 1.0 where the cell is in contact (a cell that loses contact relaxes).
    dx, dy: displacement of the object's surface over each cell during the step, mm ([E] or [C, E]).
    kinetic_ratio: mu_k / mu_s (a sliding cell is held at the kinetic limit).
  """
  limit = np.where(slipping, kinetic_ratio * limit_static, limit_static)
  return _capped(sx, sy, limit, limit * limit, touching, dx, dy)


def _capped(sx, sy, limit, limit2, touching, dx, dy):
  """The body of `brush_step` with the step's limits (and their squares) given; in-place arithmetic."""
  tx = sx + dx
  tx *= touching
  ty = sy + dy
  ty *= touching
  mag2 = tx * tx
  mag2 += ty * ty
  slip = mag2 > limit2
  np.maximum(mag2, 1e-30, out=mag2)
  np.sqrt(mag2, out=mag2)
  scale = np.divide(limit, mag2, out=mag2)
  scale[~slip] = 1.0
  tx *= scale
  ty *= scale
  return tx, ty, slip


class Patch:
  """The contact of both fingertips in one physics step: their cells stacked, [K, E] arrays.

  Attributes:
    sx, sy, slipping: brush state before the step.
    limit_static: static stretch limit (mm); touching: 1.0 where in contact.
    ux, uy: the load direction (world down) in each cell's pad frame ([K, 1] or [K, E] / [E]).
    weight: k_t * cell area, N/mm: a cell's traction per mm of stretch, times its area.
    kinetic_ratio: mu_k / mu_s.
  """

  def __init__(self, sx, sy, slipping, limit_static, touching, ux, uy, weight, kinetic_ratio: float):
    self.sx, self.sy, self.slipping, self.limit_static, self.touching = sx, sy, slipping, limit_static, touching
    self.ux, self.uy, self.weight, self.kinetic_ratio = ux, uy, weight, kinetic_ratio
    self.limit = np.where(slipping, kinetic_ratio * limit_static, limit_static)  # this step's Coulomb caps
    self.limit2 = self.limit * self.limit

  def step(self, slide_E: np.ndarray):
    """Brush state (sx, sy, slipping) after the object slides by `slide_E` (mm) along the load."""
    return _capped(self.sx, self.sy, self.limit, self.limit2, self.touching, slide_E * self.ux, slide_E * self.uy)

  def force(self, sx: np.ndarray, sy: np.ndarray) -> np.ndarray:
    """[E] upward force (N) on the object of the brush state (sx, sy)."""
    along = sx * self.ux
    along += sy * self.uy
    along *= self.weight
    return cell_sum(along)

  def bound(self) -> np.ndarray:
    """[E] a slide beyond which every cell slips (the traction is saturated)."""
    reach = self.limit_static + np.sqrt(self.sx * self.sx + self.sy * self.sy)
    return reach.max(axis=0, initial=0.0)


@dataclasses.dataclass
class Slide:
  """Solution of the load balance for every episode of a batch.

  slide: [E] mm; saturated: [E] bool, the load exceeds what friction can carry (gross slip; `slide`
  is then the bound); saturated_down: the same against a downward load; capacity: [E] N, the
  saturated upward friction force (what the pads carry in gross slip; inf where not computed).
  """

  slide: np.ndarray
  saturated: np.ndarray
  saturated_down: np.ndarray
  capacity: np.ndarray
  state: tuple | None = None  # (sx, sy, slipping) at `slide`, where every episode was evaluated there


def solve_slide(patch: Patch, compliance_E: np.ndarray, rhs_E: np.ndarray,
                iterations: int = SOLVE_ITERATIONS) -> Slide:
  """Solves F(s) + kappa * s = rhs for the slide s, F = the patch's total friction force.

  F is nondecreasing and bounded (each cell's traction is capped), so +-bound (every cell
  saturated beyond it) brackets the root. Newton steps from s = 0 with the slope of the sticking
  cells (exact for a piecewise linear F once the set of sticking cells is right), safeguarded by
  bisection of the bracket; an episode stops moving once its residual is below `TOLERANCE_N`, so
  its answer does not depend on how long the other episodes of the batch take. kappa > 0 (a
  spring in series: the finger flexure while the object rests on the table) always has a root,
  beyond the bound if need be (the fingertips then slide along the object); with kappa = 0 (a
  held object that must carry rhs = m (g + a)) there is none when rhs exceeds the pads'
  capacity: gross slip.

  Args:
    patch: both fingertips' contact; compliance_E: [E] kappa, N/mm; rhs_E: [E] N.
  """
  bound = patch.bound() * (1 + 1e-9) + 1e-9

  last = {}

  def residual(s):
    sx, sy, slip = patch.step(s)
    last.update(s=s, state=(sx, sy, slip))
    return patch.force(sx, sy) + compliance_E * s - rhs_E, slip

  s = np.zeros_like(bound)
  g, slip = residual(s)
  at_zero = last["state"]
  up = g <= 0  # the root lies in [0, +inf)
  end = np.where(up, bound, -bound)
  g_end, _ = residual(end)
  last.update(s=s, state=at_zero)
  capacity = g_end - compliance_E * end + rhs_E  # F(+bound) where the load pulls up: what friction can carry
  inside = np.where(up, g_end >= 0, g_end <= 0)
  a, b = np.where(up, 0.0, -bound), np.where(up, bound, 0.0)
  done = ~inside | (np.abs(g) <= TOLERANCE_N)
  for _ in range(iterations):
    if done.all():
      break
    slope = cell_sum(patch.weight * (patch.touching * ~slip)) + compliance_E
    newton = s - g / np.where(slope > 0, slope, 1.0)
    step = np.where((slope > 0) & (newton > a) & (newton < b), newton, 0.5 * (a + b))
    s = np.where(done, s, step)
    g_new, slip = residual(s)
    g = np.where(done, g, g_new)
    a, b = np.where(~done & (g <= 0), s, a), np.where(~done & (g >= 0), s, b)
    done = done | (np.abs(g) <= TOLERANCE_N)
  safe = np.where(compliance_E > 0, compliance_E, 1.0)
  beyond = end - g_end / safe  # F is flat beyond the bound: the spring takes the rest
  saturated = ~inside & (compliance_E <= 0)
  slide = np.where(inside, s, np.where(saturated, end, beyond))
  state = last["state"] if np.array_equal(last["s"], slide) else None
  return Slide(slide, saturated & up, saturated & ~up, np.where(up, capacity, np.inf), state)


def wrench(pressure_CxE, qx_CxE, qy_CxE, x_CxE, y_CxE, cell_area: float) -> np.ndarray:
  """[E, 6] (fx, fy, fz N; tx, ty, tz N*m) the object exerts on the sensor, as `sim.contact.wrench`."""
  fx = cell_sum(qx_CxE) * cell_area
  fy = cell_sum(qy_CxE) * cell_area
  fz = -cell_sum(pressure_CxE) * cell_area
  tx = -cell_sum(y_CxE * pressure_CxE) * cell_area / 1000
  ty = cell_sum(x_CxE * pressure_CxE) * cell_area / 1000
  tz = cell_sum(x_CxE * qy_CxE - y_CxE * qx_CxE) * cell_area / 1000
  return np.stack([fx, fy, fz, tx, ty, tz], axis=-1)
