"""HPT-sim contact mechanics: indentation, Coulomb friction (stick, partial slip, gross slip), wrench."""

import dataclasses
import math

import numpy as np
import pytest

from data_pipelines.sim import contact as sim_contact
from data_pipelines.sim import episodes as sim_episodes
from data_pipelines.sim import motions as sim_motions
from data_pipelines.sim import objects as sim_objects


def _sphere_gap(pad, radius=5.0):
  x, y = pad.grid()
  side = sim_objects.Side("sphere", radius)
  return sim_objects.macro_height(side, x, y) + pad.dome()


def test_more_indentation_gives_more_force_and_area():
  pad, _ = sim_episodes.sensor_pad("gsmini")
  gap = _sphere_gap(pad)
  depths = np.array([0.1, 0.3, 0.6, 1.0, 1.5], np.float32)
  pen = sim_contact.penetration(gap, depths)
  force = sim_contact.normal_force(gap, depths, pad.normal_stiffness, pad.cell_area)
  area = (pen > 0).sum(axis=(1, 2)) * pad.cell_area
  assert np.all(np.diff(force) > 0) and np.all(np.diff(area) > 0)
  # Winkler sphere: N = k * cap volume = k pi d^2 (R - d / 3), area pi (2 R d - d^2).
  r = 5.0
  np.testing.assert_allclose(force, pad.normal_stiffness * math.pi * depths ** 2 * (r - depths / 3), rtol=0.05)
  np.testing.assert_allclose(area, math.pi * (2 * r * depths - depths ** 2), rtol=0.1)


def test_depth_for_force_inverts_the_force_law():
  pad, _ = sim_episodes.sensor_pad("xela")
  gap = _sphere_gap(pad, 8.0)
  targets = np.array([0.0, 0.5, 3.0, 12.0, 35.0])
  depth = sim_contact.depth_for_force(gap, targets, pad.normal_stiffness, pad.cell_area)
  got = sim_contact.normal_force(gap, depth, pad.normal_stiffness, pad.cell_area)
  np.testing.assert_allclose(got, targets, rtol=0.02, atol=0.01)


def test_soft_object_spreads_load_and_dents_the_gel_less():
  k_gel = 1.0
  k_hard, share_hard = sim_contact.series_stiffness(k_gel, 200.0)
  k_soft, share_soft = sim_contact.series_stiffness(k_gel, 0.1)
  assert k_soft < k_hard and share_soft < 0.1 < 0.99 < share_hard
  pad, _ = sim_episodes.sensor_pad("gsmini")
  gap = _sphere_gap(pad, 20.0)
  area = {}
  for name, k in (("hard", k_hard), ("soft", k_soft)):
    d = sim_contact.depth_for_force(gap, np.array([5.0]), k, pad.cell_area)
    area[name] = (sim_contact.penetration(gap, d) > 0).sum()
  assert area["soft"] > 2 * area["hard"]  # same force, much larger contact


def test_brush_sticks_then_slides_at_the_coulomb_limit():
  k_t, mu_s, mu_k = 0.5, 0.6, 0.5
  brush = sim_contact.Brush((1,), k_t, mu_s, mu_k)
  p = np.array([1.0], np.float32)
  step = np.array([[0.05, 0.0]], np.float32)
  traction = [float(brush.step(p, step)[0, 0]) for _ in range(40)]
  stick = np.array(traction[:20])
  expected = k_t * 0.05 * np.arange(1, 21)
  sticking = expected <= mu_s * 1.0
  np.testing.assert_allclose(stick[sticking], expected[sticking], rtol=1e-5)  # elastic while stuck
  assert max(traction) <= mu_s + 1e-6  # never beyond static friction
  assert traction[-1] == pytest.approx(mu_k, rel=1e-5)  # kinetic friction while sliding
  # Reversing the motion re-sticks: the traction leaves the limit at once.
  back = float(brush.step(p, -step)[0, 0])
  assert back == pytest.approx(mu_k - k_t * 0.05, rel=1e-4)
  # Losing contact releases the bristle.
  assert float(np.abs(brush.step(np.zeros(1, np.float32), step)).max()) == 0.0


def _slide_on_sphere(seed=0, kinetic_ratio=None, pad_name="gsmini", normal=8.0):
  pad, fscale = sim_episodes.sensor_pad(pad_name)
  side = sim_objects.PROBES[0].sides[0]
  if kinetic_ratio is not None:
    side = dataclasses.replace(side, kinetic_ratio=kinetic_ratio)
  rng = np.random.default_rng(seed)
  t = sim_motions.sample_times(4.0, 200.0)
  track = sim_motions.slip_rig_track(rng, t, pad_mm=(pad.width_mm, pad.height_mm), probe_radius_mm=3.0,
                                     max_force=normal)
  surface = sim_objects.Surface(side, rng, 60.0, 0.2)
  return sim_episodes.simulate_side(pad, surface, track, fscale)


@pytest.mark.parametrize("seed,kinetic_ratio", [(0, 1.0), (1, 1.0), (0, None), (2, None)])
def test_gross_slip_starts_only_when_traction_reaches_mu_n(seed, kinetic_ratio):
  res = _slide_on_sphere(seed, kinetic_ratio)
  shear = np.hypot(res.wrench[:, 0], res.wrench[:, 1])
  normal = -res.wrench[:, 2]
  touching = normal > 0.05
  gross = (res.slip_fraction > 0.999) & touching
  assert gross.any(), "the slide never reached gross slip"
  onset = int(np.argmax(gross))
  ratio = np.where(touching, shear / np.maximum(normal, 1e-9), 0.0)
  # Traction never exceeds static friction, and stays below it until gross slip ...
  assert np.all(ratio <= res.mu_static * (1 + 1e-3))
  # ... gross slip begins only once the traction has reached the sliding limit mu N: exactly
  # mu_s N when mu_k = mu_s; between mu_k N and mu_s N otherwise (the edge already slides at mu_k).
  if kinetic_ratio == 1.0:
    assert ratio[onset] == pytest.approx(res.mu_static, rel=0.02)
  assert np.all(ratio[gross] >= res.mu_kinetic * 0.98)
  assert ratio[onset] <= res.mu_static * (1 + 1e-3)
  # Gross slip is preceded by partial slip that starts at the contact edge (lowest pressure).
  partial = np.flatnonzero((res.slip_fraction > 0) & (res.slip_fraction < 0.999) & touching)
  assert len(partial) and partial[0] < onset
  assert np.all(ratio[partial[0]:onset] < res.mu_static * (1 + 1e-3))
  k = partial[0]
  p = res.pressure[k]
  in_contact = p > 0
  trac = np.hypot(res.traction[k, :, 0], res.traction[k, :, 1])
  slipping = in_contact & (trac >= res.mu_static * p * (1 - 1e-4))
  assert slipping.any()
  assert np.median(p[slipping]) < np.median(p[in_contact])
  # Once sliding steadily, the traction sits at kinetic friction.
  late = slice(onset + 100, onset + 300)
  np.testing.assert_allclose(ratio[late], res.mu_kinetic, rtol=0.05)


def test_wrench_of_a_twist_is_a_torque_about_the_normal():
  pad, _ = sim_episodes.sensor_pad("tac02")
  x, y = pad.grid()
  side = sim_objects.Side("disk", 0.3, 4.0, stiffness=300.0, friction=0.8)
  surface = sim_objects.Surface(side, np.random.default_rng(0), 40.0, 0.2)
  t = sim_motions.sample_times(1.0, 200.0)
  angle = np.radians(3.0) * sim_motions.smooth_step(t, 0.4, 0.8)
  track = sim_motions.Track(t, np.where(t < 0.1, 0.0, 10.0 * sim_motions.smooth_step(t, 0.1, 0.3)),
                            np.zeros((len(t), 2)), np.zeros((len(t), 2)), angle, 0.1, "twist")
  res = sim_episodes.simulate_side(pad, surface, track)
  w = res.wrench[-1]
  assert w[2] == pytest.approx(-10.0, rel=0.03)          # pressing: fz = -N
  assert abs(w[0]) < 0.05 * 10 and abs(w[1]) < 0.05 * 10  # centred twist: no net shear
  assert w[5] > 0.005                                     # counter-clockwise twist: +tz (N*m)
  assert abs(w[3]) < 1e-3 and abs(w[4]) < 1e-3            # centred load: no tilting moment
