"""The learning-rate schedule: the paper's warm-up and cosine, and the optional restart."""

import ml_collections
import numpy as np
import optax
import pytest

from experiments.configs import htt_paper
from experiments.training.config_validation import ConfigError, validate
from htt_jax.pretraining import schedules


def _optim(**restart):
  c = htt_paper.get_config().optim
  c.peak_lr, c.init_lr, c.end_lr, c.warmup_steps = 1e-3, 1e-5, 1e-6, 50
  for key, value in restart.items():
    c[key] = value
  return c


def test_without_a_restart_the_schedule_is_the_papers_warmup_cosine():
  lr = schedules.learning_rate(_optim(), 1500)
  paper = optax.warmup_cosine_decay_schedule(1e-5, 1e-3, 50, 1500, 1e-6)
  steps = np.arange(0, 1501, 7)
  np.testing.assert_allclose([lr(t) for t in steps], [paper(t) for t in steps], rtol=1e-6)


def test_the_restart_warms_up_from_where_the_first_schedule_is_then_decays_to_end_lr():
  first = schedules.learning_rate(_optim(), 1500)
  lr = schedules.learning_rate(
      _optim(restart_step=1300, restart_peak_lr=3e-4, restart_warmup_steps=100), 1500)
  before = np.arange(0, 1300, 13)
  np.testing.assert_allclose([lr(t) for t in before], [first(t) for t in before], rtol=1e-6)
  np.testing.assert_allclose(float(lr(1300)), float(first(1300)), rtol=1e-5)  # no jump at k
  np.testing.assert_allclose(float(lr(1350)), (float(first(1300)) + 3e-4) / 2, rtol=1e-5)
  np.testing.assert_allclose(float(lr(1400)), 3e-4, rtol=1e-6)  # the second peak
  np.testing.assert_allclose(float(lr(1500)), 1e-6, rtol=1e-5)
  tail = [float(lr(t)) for t in range(1400, 1501)]
  assert all(a > b for a, b in zip(tail, tail[1:]))  # cosine down from the peak
  assert float(lr(1400)) > 5 * float(first(1400))  # the point: alignment no longer at the tail


def test_adaptation_optimiser_configs_without_restart_keys_read_as_no_restart():
  c = ml_collections.ConfigDict(dict(peak_lr=1e-3, init_lr=1e-5, end_lr=1e-5, warmup_steps=10))
  lr = schedules.learning_rate(c, 100)
  np.testing.assert_allclose(float(lr(10)), 1e-3, rtol=1e-6)


def test_a_restart_without_a_peak_or_past_the_end_fails_naming_the_key():
  from experiments.configs import htt_tiny
  c = htt_tiny.get_config()
  c.optim.restart_step = 150
  with pytest.raises(ConfigError, match=r"^config\.optim\.restart_peak_lr:"):
    validate(c)
  c.optim.restart_peak_lr = 3e-4
  validate(c)
  c.optim.restart_step = c.total_steps
  with pytest.raises(ConfigError, match=r"^config\.optim\.restart_step:.*below total_steps"):
    validate(c)
