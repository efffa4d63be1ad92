"""The paper's metrics against hand-computed values, and the probe's class balancing (numpy only)."""

import numpy as np
import pytest

from experiments.evaluation.probe import metrics as pm
from experiments.evaluation.probe.data import renormalize
from experiments.evaluation.probe.heads import Task, task_loss
from experiments.evaluation.probe.train import ProbeConfig, batch_indices, class_weights


def test_macro_f1_with_a_class_missing_from_labels_and_predictions():
  # Class 1 ("incipient") never occurs: its F1 is 0/0 -> 0 and it still counts in the mean.
  y_true = [0, 0, 2, 2, 2]
  y_pred = [0, 2, 2, 2, 0]
  m = pm.slip_metrics(y_true, y_pred, ("static", "incipient", "slide"))
  # class 0: tp 1, fp 1, fn 1 -> 2/4; class 2: tp 2, fp 1, fn 1 -> 4/6.
  assert m["f1_static"] == pytest.approx(50.0)
  assert m["f1_incipient"] == 0.0
  assert m["f1_slide"] == pytest.approx(200.0 / 3)
  assert m["macro_f1"] == pytest.approx((50.0 + 200.0 / 3) / 3)
  assert m["accuracy"] == pytest.approx(60.0)
  assert m["support"] == [2, 0, 3]
  assert m["confusion"] == [[1, 0, 1], [0, 0, 0], [1, 0, 2]]


def test_f1_of_a_predicted_but_absent_class_is_zero():
  f1 = pm.per_class_f1([0, 0], [0, 1], 3)
  np.testing.assert_allclose(f1, [200.0 / 3, 0.0, 0.0])


def test_collapse_to_the_dominant_class_gives_a_third_of_its_f1():
  # The paper's Scratch rows: always "slide" -> macro-F1 = F1_slide / 3.
  y_true = np.array([0] * 3 + [1] * 2 + [2] * 15)
  m = pm.slip_metrics(y_true, np.full(20, 2), ("static", "incipient", "slide"))
  assert m["f1_slide"] == pytest.approx(100 * 2 * 15 / (2 * 15 + 5))
  assert m["macro_f1"] == pytest.approx(m["f1_slide"] / 3)


def test_per_axis_force_mae():
  f_true = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, -3.0]])
  f_pred = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, -1.0]])
  m = pm.force_metrics(f_true, f_pred)
  assert (m["mae_x"], m["mae_y"], m["mae_z"]) == pytest.approx((0.5, 1.0, 1.0))
  assert m["mae_3d"] == pytest.approx(2.5 / 3)  # mean of the three axes
  assert m["mae_shear"] == pytest.approx(0.75)  # mean of x and y
  assert m["mae_normal"] == pytest.approx(1.0)  # z
  with pytest.raises(ValueError, match=r"\[N, 3\]"):
    pm.force_metrics(f_true[:, :2], f_pred[:, :2])


def test_accuracy_confusion_and_seed_summary():
  assert pm.accuracy([1, 2, 3, 4], [1, 2, 0, 4]) == 75.0
  assert pm.confusion_matrix([0, 1, 1], [1, 1, 0], 2).tolist() == [[0, 1], [1, 1]]
  with pytest.raises(ValueError, match="outside"):
    pm.confusion_matrix([0, 5], [0, 1], 3)
  s = pm.summarize([{"seed": 0, "accuracy": 1.0}, {"seed": 1, "accuracy": 2.0},
                    {"seed": 2, "accuracy": 3.0}])
  assert s["accuracy"]["mean"] == 2.0 and s["accuracy"]["std"] == pytest.approx(1.0)  # ddof = 1
  assert "seed" not in s


def test_inverse_frequency_weights_and_weighted_loss():
  task = Task("slip", 3)
  w = class_weights(task, np.array([0, 0, 0, 1]), "weights")
  np.testing.assert_allclose(w, [4 / 9, 4 / 3, 0.0], rtol=1e-6)
  np.testing.assert_array_equal(class_weights(task, np.array([0, 1]), "none"), np.ones(3))
  logits = np.array([[2.0, 0.0, 0.0], [0.0, 3.0, 0.0]], np.float32)
  y = np.array([0, 1])
  # Weight 0 on class 1: the loss is the first sample's cross-entropy alone.
  only_first = float(task_loss(task, logits, y, np.array([1.0, 0.0, 1.0], np.float32)))
  ce0 = -np.log(np.exp(2.0) / (np.exp(2.0) + 2.0))
  assert only_first == pytest.approx(ce0, rel=1e-5)


def test_balanced_sampling_draws_classes_equally_often():
  y = np.array([0] * 90 + [1] * 9 + [2] * 1)
  cfg = ProbeConfig(steps=200, batch_size=30, class_balance="sampling")
  idx = batch_indices(Task("slip", 3), y, cfg, seed=0)
  freq = np.bincount(y[idx.ravel()], minlength=3) / idx.size
  np.testing.assert_allclose(freq, 1 / 3, atol=0.03)
  plain = batch_indices(Task("slip", 3), y, ProbeConfig(steps=10, batch_size=50), seed=0)
  # Without balancing every window is seen once per epoch.
  assert sorted(plain.ravel()[:100].tolist()) == list(range(100))


def test_renormalize_equals_normalising_with_the_other_statistics():
  rng = np.random.default_rng(0)
  raw = rng.normal(3.0, 2.0, size=(5, 4, 3)).astype(np.float32)
  a = (np.array([1.0, 2.0, 3.0], np.float32), np.array([0.5, 1.0, 2.0], np.float32))
  b = (np.array([0.0, -1.0, 4.0], np.float32), np.array([3.0, 0.25, 1.0], np.float32))
  np.testing.assert_allclose(renormalize((raw - a[0]) / a[1], a, b), (raw - b[0]) / b[1],
                             rtol=1e-5, atol=1e-5)


def test_best_index_is_lowest_for_force_highest_otherwise_and_first_of_ties():
  from experiments.evaluation.probe.metrics import best_index
  assert best_index("force", [1.2, 0.9, 0.9, 1.5]) == 1
  assert best_index("classification", [30.0, 41.0, 41.0, 12.0]) == 1
  assert best_index("slip", [50.0, 49.0]) == 0
