"""`blocks.attention` (hand-written backward) is the function of `jax.nn.dot_product_attention`,
values and gradients, for self- and cross-attention shapes, float32 and bfloat16."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import step_profile
from htt_jax.model import blocks


def _inputs(b, l, s, h, k, dtype, logit_scale=2.0):
  kq, kk, kv, kw = jax.random.split(jax.random.key(0), 4)
  q = jax.random.normal(kq, (b, l, h, k)) * logit_scale
  key = jax.random.normal(kk, (b, s, h, k)) * logit_scale
  v = jax.random.normal(kv, (b, s, h, k))
  w = jax.random.normal(kw, (b, l, h, k))  # a cotangent that weights every output differently
  return [x.astype(dtype) for x in (q, key, v)], w


def _value_and_grads(fn, q, k, v, w):
  loss = lambda q, k, v: jnp.sum(fn(q, k, v).astype(jnp.float32) * w)
  return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(q, k, v)


@pytest.mark.parametrize("shape", [(2, 7, 7, 3, 16), (2, 7, 5, 3, 16), (1, 33, 64, 2, 8)],
                         ids=["self", "cross", "long_source"])
def test_values_and_gradients_equal_jax_dot_product_attention(shape):
  (q, k, v), w = _inputs(*shape, jnp.float32)
  np.testing.assert_allclose(blocks.attention(q, k, v), jax.nn.dot_product_attention(q, k, v),
                             rtol=1e-5, atol=1e-5)
  (value, grads), (ref_value, ref_grads) = (_value_and_grads(f, q, k, v, w) for f in
                                            (blocks.attention, jax.nn.dot_product_attention))
  # The value sums outputs x cotangent with cancellation (|value| << the sum of |terms|), so its
  # float32 rounding depends on the machine's summation order: allowed about one ulp of the summed
  # magnitudes.
  terms = jnp.abs(jax.nn.dot_product_attention(q, k, v) * w).sum()
  np.testing.assert_allclose(value, ref_value, rtol=1e-5, atol=1e-7 * float(terms))
  for name, g, ref in zip("qkv", grads, ref_grads):
    assert g.shape == ref.shape and g.dtype == ref.dtype, name
    np.testing.assert_allclose(g, ref, rtol=1e-4, atol=1e-5 * float(jnp.abs(ref).max()),
                               err_msg=f"d/d{name}")


def test_large_logits_stay_finite_and_match():
  (q, k, v), w = _inputs(2, 9, 9, 3, 16, jnp.float32, logit_scale=30.0)  # logits in the 1000s
  (_, grads), (_, ref_grads) = (_value_and_grads(f, q, k, v, w) for f in
                                (blocks.attention, jax.nn.dot_product_attention))
  for g, ref in zip(grads, ref_grads):
    assert np.isfinite(np.asarray(g)).all()
    np.testing.assert_allclose(g, ref, rtol=1e-3, atol=1e-4 * float(jnp.abs(ref).max()))


def test_bfloat16_inputs_keep_their_dtype_and_stay_close():
  (q, k, v), w = _inputs(2, 16, 16, 3, 32, jnp.bfloat16)
  out = blocks.attention(q, k, v)
  assert out.dtype == jnp.bfloat16
  ref = jax.nn.dot_product_attention(q, k, v)
  np.testing.assert_allclose(np.asarray(out, np.float32), np.asarray(ref, np.float32), atol=5e-2)
  (_, grads), (_, ref_grads) = (_value_and_grads(f, q, k, v, w) for f in
                                (blocks.attention, jax.nn.dot_product_attention))
  for g, ref in zip(grads, ref_grads):
    assert g.dtype == jnp.bfloat16
    err = float(jnp.abs(g.astype(jnp.float32) - ref.astype(jnp.float32)).max())
    assert err <= 3e-2 * float(jnp.abs(ref.astype(jnp.float32)).max())


def test_each_query_attends_only_over_its_own_sample_and_head():
  (q, k, v), _ = _inputs(2, 5, 6, 2, 8, jnp.float32)
  out = blocks.attention(q, k, v)
  v2 = v.at[1, :, 1].set(100.0)  # sample 1, head 1's values only
  out2 = blocks.attention(q, k, v2)
  np.testing.assert_array_equal(out2[0], out[0])
  np.testing.assert_array_equal(out2[1, :, 0], out[1, :, 0])
  np.testing.assert_allclose(out2[1, :, 1], 100.0, rtol=1e-5)  # a convex mix of 100s


def test_the_profile_finds_both_passes_of_attention_by_their_scope():
  block, x = blocks.Block(48, 3), jnp.ones((2, 7, 48))
  params = block.init(jax.random.key(0), x)
  grad = jax.jit(jax.grad(lambda p, x: jnp.sum(block.apply(p, x) ** 2)))
  names = set(re.findall(r'op_name="([^"]*)"', grad.lower(params, x).compile().as_text()))
  scoped = {n for n in names if blocks.ATTENTION_SCOPE in n}
  assert {step_profile.direction(n) for n in scoped} == {"forward", "backward"}
  assert any("exp" in n for n in scoped) and any("dot_general" in n for n in scoped)
  for n in scoped:
    assert step_profile.category({"opcode": "fusion", "op_name": n, "has_dot": True,
                                  "inner": []}) == "attention"
  mlp = next(n for n in names if "/mlp/" in n and n.endswith("dot_general"))
  assert step_profile.category({"opcode": "fusion", "op_name": mlp, "has_dot": True,
                                "inner": []}) == "matmul"

