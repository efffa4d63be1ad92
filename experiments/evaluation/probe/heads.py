"""Task heads on pooled trunk tokens (the mean, DESIGN §9; or `ProbeConfig.pool`) and the tasks they solve.

  linear probe: standardise(pooled [B, D]) -> Dense(out)      (frozen backbone)
  finetune:     pooled [B, D] -> Dense(D) -> GELU -> Dense(out) (trained with E_i + T)

A task says what the head predicts: 20 object logits (classification), 3 slip logits, or the
3-D force (fx, fy, fz) regressed in units of the training set's per-axis standard deviation.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax.numpy as jnp
import optax

TASKS = ("classification", "force", "slip")


@dataclasses.dataclass(frozen=True)
class Task:
  """name: one of TASKS; out_dim: head width; kind: "classify" (cross-entropy on integer labels)
  or "regress" (mean squared error on standardised targets)."""

  name: str
  out_dim: int

  @property
  def kind(self) -> str:
    return "regress" if self.name == "force" else "classify"


class LinearHead(nn.Module):
  out_dim: int

  @nn.compact
  def __call__(self, pooled_BxD):
    # Zero init: every seed starts from the same (uninformative) predictor, as MAE's probe.
    return nn.Dense(self.out_dim, kernel_init=nn.initializers.zeros, name="linear")(pooled_BxD)


class MLPHead(nn.Module):
  out_dim: int

  @nn.compact
  def __call__(self, pooled_BxD):
    d = pooled_BxD.shape[-1]
    x = nn.gelu(nn.Dense(d, name="hidden")(pooled_BxD))
    return nn.Dense(self.out_dim, kernel_init=nn.initializers.zeros, name="out")(x)


def head_module(mode: str, out_dim: int) -> nn.Module:
  if mode == "linear":
    return LinearHead(out_dim)
  if mode == "finetune":
    return MLPHead(out_dim)
  raise ValueError(f"unknown probe mode {mode!r}; modes are 'linear' and 'finetune'")


def task_loss(task: Task, out_BxK, y_B, weights_K=None):
  """Mean loss of a batch: cross-entropy (optionally class-weighted) or MSE, in float32.

  Args:
    out_BxK: head outputs (logits, or standardised force predictions).
    y_B: int labels [B] (classify) or standardised targets [B, 3] (regress).
    weights_K: optional per-class loss weights (classify only); the batch loss is then the
      weighted mean sum_b w[y_b] l_b / sum_b w[y_b].
  """
  out_BxK = out_BxK.astype(jnp.float32)
  if task.kind == "regress":
    return jnp.mean(jnp.square(out_BxK - y_B))
  per = optax.softmax_cross_entropy_with_integer_labels(out_BxK, y_B)
  if weights_K is None:
    return per.mean()
  w = weights_K[y_B]
  return jnp.sum(w * per) / jnp.maximum(jnp.sum(w), 1e-12)
