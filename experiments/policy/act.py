"""The policy: an ACT-style transformer over observation tokens that predicts a chunk of K actions.

ACT (Zhao et al. 2023, "Learning Fine-Grained Bimanual Manipulation with Low-Cost Hardware"): the
observation becomes a set of tokens (here: one qpos token, one per fingertip wrench, and the
tactile embedding tokens of each fingertip), a transformer encoder mixes them, and a
decoder of K learned queries cross-attends to them; query k predicts the action k steps ahead.

Deterministic variant: no CVAE (no style variable z). ACT's CVAE models the multi-modality of
human demonstrations; the paper's own ablation found it barely matters on scripted demonstrations,
and ours come from a scripted expert with privileged state (one action per state). Trained with
L1 on the chunk like ACT (`experiments.policy.train`).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax.numpy as jnp

from htt_jax.model.blocks import Block, CrossBlock, layer_norm


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
  """Architecture of the policy.

  Attributes:
    chunk: K, actions predicted per observation (K = 10: 0.5 s at 20 Hz).
    dim: token width.
    num_heads: attention heads.
    encoder_depth, decoder_depth: transformer blocks over the observation tokens / the queries.
    mlp_ratio: MLP width over `dim`.
  """

  chunk: int = 10
  dim: int = 64
  num_heads: int = 4
  encoder_depth: int = 2
  decoder_depth: int = 1
  mlp_ratio: float = 4.0


class ACT(nn.Module):
  """obs -> actions [B, K, A].

  obs is a dict: "qpos" [B, Q], and optionally "wrench" [B, F, 6] (F fingertips) and "tactile"
  (one [B, N_f, E_f] array per fingertip: its embedding tokens). Every input is
  projected to `dim` by its own linear layer and gets a learned embedding of its group (qpos,
  wrench of fingertip f, tactile of fingertip f) plus, for tactile tokens, one per token index.
  """

  action_dim: int
  config: PolicyConfig = PolicyConfig()

  @nn.compact
  def __call__(self, obs) -> jnp.ndarray:
    c = self.config
    init = nn.initializers.normal(0.02)
    dense = lambda name: nn.Dense(c.dim, kernel_init=nn.initializers.xavier_uniform(), name=name)
    groups = [dense("qpos_in")(obs["qpos"].astype(jnp.float32))[:, None]]  # [B, 1, D]
    if "wrench" in obs:
      w_BxFxD = dense("wrench_in")(obs["wrench"].astype(jnp.float32))
      groups += [w_BxFxD[:, f:f + 1] for f in range(w_BxFxD.shape[1])]
    for f, t_BxNxE in enumerate(obs.get("tactile", ())):
      t_BxNxD = dense(f"tactile{f}_in")(t_BxNxE.astype(jnp.float32))
      groups.append(t_BxNxD + self.param(f"tactile{f}_pos", init, (t_BxNxD.shape[1], c.dim)))
    group_embed = self.param("group_embed", init, (len(groups), c.dim))
    x_BxLxD = jnp.concatenate([g + group_embed[i] for i, g in enumerate(groups)], axis=1)
    for i in range(c.encoder_depth):
      x_BxLxD = Block(c.dim, c.num_heads, c.mlp_ratio, name=f"encoder{i}")(x_BxLxD)
    x_BxLxD = layer_norm("encoder_norm")(x_BxLxD)
    queries = self.param("queries", init, (c.chunk, c.dim))
    q_BxKxD = jnp.broadcast_to(queries, (x_BxLxD.shape[0],) + queries.shape)
    for i in range(c.decoder_depth):
      q_BxKxD = CrossBlock(c.dim, c.num_heads, c.mlp_ratio, name=f"decoder{i}")(q_BxKxD, x_BxLxD)
    q_BxKxD = layer_norm("decoder_norm")(q_BxKxD)
    return nn.Dense(self.action_dim, kernel_init=nn.initializers.zeros, name="action_out")(q_BxKxD)
