"""The Page-CUSUM slip labeller on synthetic wrenches with known change points."""

import dataclasses

import numpy as np
import pytest

from data_pipelines import slip_labels
from data_pipelines.slip_labels import INCIPIENT, SLIDE, STATIC, SlipLabelParams, label_slip


def _wrench(mu, fz=5.0, noise=0.002, seed=0):
  """[T, 6] wrench whose friction ratio follows `mu` (shear split over x and y), with noise."""
  rng = np.random.default_rng(seed)
  mu = np.asarray(mu, dtype=np.float64)
  fz = np.broadcast_to(np.asarray(fz, dtype=np.float64), mu.shape)
  shear = (mu + noise * rng.standard_normal(len(mu))) * (fz + 1e-3)
  w = np.zeros((len(mu), 6))
  w[:, 0], w[:, 1], w[:, 2] = 0.8 * shear, 0.6 * shear, -fz  # fz sign: pressing is negative
  w[:, 3:] = 0.01 * rng.standard_normal((len(mu), 3))
  return w.astype(np.float32)


def _step(t=400, change=200, low=0.1, high=0.5):
  mu = np.full(t, low)
  mu[change:] = high
  return mu


@pytest.mark.parametrize("seed", range(5))
def test_step_change_gives_slide_from_the_change_point_and_incipient_before(seed):
  params = SlipLabelParams()
  labels = label_slip(_wrench(_step(), seed=seed), params)
  slide = np.flatnonzero(labels == SLIDE)
  assert abs(slide[0] - 200) <= 2
  assert (labels[slide[0]:] == SLIDE).all()  # the slide persists while mu stays high
  onset = slide[0]
  assert (labels[onset - params.incipient_frames:onset] == INCIPIENT).all()
  assert (labels[:onset - params.incipient_frames] == STATIC).all()


def test_gradual_rise_is_found_near_its_start():
  mu = np.full(500, 0.1)
  mu[250:] = 0.1 + np.minimum(np.arange(250) * 0.01, 0.4)  # ramps to 0.5 over 40 frames
  labels = label_slip(_wrench(mu), SlipLabelParams())
  onset = np.flatnonzero(labels == SLIDE)[0]
  assert 248 <= onset <= 256


def test_trigger_onset_is_the_detection_frame_and_never_before_the_changepoint():
  w = _wrench(_step(change=150, high=0.12), noise=0.002, seed=3)  # a 10-sigma shift, slow-ish to detect
  cp = label_slip(w, SlipLabelParams(onset="changepoint"))
  trig = label_slip(w, SlipLabelParams(onset="trigger"))
  cp_onset, trig_onset = np.flatnonzero(cp == SLIDE)[0], np.flatnonzero(trig == SLIDE)[0]
  assert abs(cp_onset - 150) <= 1
  assert trig_onset > cp_onset  # the trigger lags the change by the CUSUM's detection delay
  assert trig_onset - 150 <= 3


@pytest.mark.parametrize("seed", range(10))
def test_noise_alone_does_not_trigger(seed):
  rng = np.random.default_rng(100 + seed)
  t = 2000
  mu = 0.15 + 0.02 * rng.standard_normal(t)  # large stationary noise, no change
  fz = 4.0 + 0.5 * rng.standard_normal(t)
  labels = label_slip(_wrench(mu, fz=fz, noise=0.0, seed=seed))
  assert (labels == STATIC).all()


def test_constant_signal_is_all_static_and_zero_std_is_guarded():
  labels = label_slip(_wrench(np.full(300, 0.2), noise=0.0))
  assert labels.dtype == np.int8 and labels.shape == (300,)
  assert (labels == STATIC).all()
  # Noise-free step: the baseline std is 0 and must not produce NaNs or miss the slide.
  labels = label_slip(_wrench(_step(), noise=0.0))
  assert np.flatnonzero(labels == SLIDE)[0] == 200


@pytest.mark.parametrize("scale", [0.05, 0.5, 3.0, 20.0])
def test_labels_are_invariant_to_force_scale(scale):
  w = _wrench(_step(change=180), seed=7)
  base = label_slip(w)
  scaled = label_slip(w * scale)
  np.testing.assert_array_equal(base, scaled)
  assert (base == SLIDE).any()


def test_two_sided_slide_ends_when_mu_falls_back_and_a_second_slip_is_found():
  mu = np.full(600, 0.1)
  mu[200:320] = 0.5
  mu[450:] = 0.45
  params = SlipLabelParams()
  labels = label_slip(_wrench(mu, seed=2), params)
  slide = labels == SLIDE
  edges = np.flatnonzero(np.diff(slide.astype(int)))
  starts, ends = edges[::2] + 1, edges[1::2] + 1
  assert len(starts) == 2 and len(ends) == 1
  assert abs(starts[0] - 200) <= 2 and abs(ends[0] - 320) <= 2 and abs(starts[1] - 450) <= 2
  assert (labels[starts[1] - params.incipient_frames:starts[1]] == INCIPIENT).all()
  assert (labels[ends[0]:starts[1] - params.incipient_frames] == STATIC).all()
  # With slide_can_end=False the first slide persists to the end of the episode.
  persist = label_slip(_wrench(mu, seed=2), dataclasses.replace(params, slide_can_end=False))
  onset = np.flatnonzero(persist == SLIDE)[0]
  assert abs(onset - 200) <= 2 and (persist[onset:] == SLIDE).all()


def test_falling_mu_is_not_slip():
  # Normal force rising under constant shear: mu drops well below baseline. The lower
  # textbook statistic sees it; no slip class is assigned.
  mu = np.full(400, 0.3)
  mu[200:] = 0.1
  w = _wrench(mu, seed=4)
  assert (label_slip(w) == STATIC).all()
  params = SlipLabelParams()
  contact = slip_labels.contact_mask(w, params.min_normal_force)
  z = slip_labels.standardize(slip_labels.friction_coefficient(w), contact, params)
  upper, lower = slip_labels.page_cusum(z, params.drift)
  assert upper.max() < params.threshold and lower[-1] > params.threshold


def test_contact_less_frames_are_static_and_left_out_of_the_baseline():
  mu = _step(t=400, change=200)
  fz = np.full(400, 5.0)
  fz[:20] = 0.0  # non-contact lead-in (reference frames); shear noise / eps would be huge
  fz[300:310] = 0.01  # lift-off mid-slide
  w = _wrench(mu, fz=fz, seed=5)
  w[:20, :2] = 0.003 * np.random.default_rng(0).standard_normal((20, 2))
  labels = label_slip(w)
  assert (labels[:20] == STATIC).all() and (labels[300:310] == STATIC).all()
  onset = np.flatnonzero(labels == SLIDE)[0]
  assert abs(onset - 200) <= 2
  assert (labels[onset:300] == SLIDE).all()
  assert (labels[310:] == SLIDE).sum() > 50  # the slide is found again after contact returns
  np.testing.assert_array_equal(slip_labels.contact_mask(w), np.abs(fz) >= 0.05)


def test_no_contact_at_all_is_static():
  w = np.zeros((100, 6), np.float32)
  w[:, 0] = 0.01
  assert (label_slip(w) == STATIC).all()


def test_bad_inputs_are_named():
  with pytest.raises(ValueError, match=r"episode 'slip/3'.*\[T, 6\]"):
    label_slip(np.zeros((10, 3)), where="episode 'slip/3'")
  w = _wrench(_step())
  w[17, 2] = np.nan
  with pytest.raises(ValueError, match="non-finite values at 1 frames.*frame 17"):
    label_slip(w)
  with pytest.raises(ValueError, match="onset"):
    SlipLabelParams(onset="middle")
