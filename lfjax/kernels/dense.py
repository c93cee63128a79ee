"""``x @ w`` whose weight gradient runs on XLA CPU's fast matmul path.

The weight gradient of ``x [..., D] @ w [D, N]`` is ``x^T dz``: a dot that
contracts the batch axis of both operands. XLA's CPU backend does not hand
that layout to its fast (XNNPACK) matmul and runs it on a slower generic
dot; it was ~1.1-1.5 of 4.2-5.1 ms of op time in an LF update
(``python -m benchmarks.profile_update``). Transposing ``x`` first, behind an
``optimization_barrier`` so that XLA does not fold the transpose back into
the dot, costs one copy of ``x`` and makes the gradient a plain matmul: LF's
cpu-preset update on Breakout ran ~10% more updates per second, with the same
parameters after 20 updates bit for bit on this backend (to float rounding in
general: ``tests/test_cells.py``).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

# The operand dtypes a product may take (Config.matmul_dtype). "bfloat16": both
# operands rounded to bfloat16, products summed in float32 and returned as float32;
# parameters, activations between products and the optimiser stay float32. On a CPU
# with AVX512_BF16 (this project's) XLA runs such a product at ~1.9x float32's GFLOP/s
# (a bfloat16 result: no faster); converting float32 operands here is a pass over the
# weights at every product, which at 128-sample batches eats most of that
# (python -m benchmarks.matmul_dtype: 1.12x at an AD cell's shape, 1.00-1.12x in training).
OPERAND_DTYPES = ("float32", "bfloat16")


def matmul(a: jax.Array, b: jax.Array, operands: str = "float32") -> jax.Array:
    """``a @ b`` on ``operands``-typed operands, a float32 result."""
    if operands == "float32":
        return a @ b
    dt = jnp.dtype(operands)
    return jnp.matmul(a.astype(dt), b.astype(dt), preferred_element_type=jnp.float32)


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def dense(x: jax.Array, w: jax.Array, operands: str = "float32") -> jax.Array:
    """``x [..., D] @ w [D, N] -> [..., N]`` (float32), on ``operands``-typed operands."""
    return matmul(x, w, operands)


def _dense_fwd(x, w, operands):
    if operands != "float32":  # the backward's products read the rounded operands: kept at half the bytes
        x, w = x.astype(operands), w.astype(operands)
    return matmul(x, w, operands), (x, w)


def _dense_bwd(operands, res, dz):
    x, w = res
    x2 = x.reshape(-1, x.shape[-1])
    dw = matmul(jax.lax.optimization_barrier(x2.T), dz.reshape(-1, dz.shape[-1]), operands)
    return matmul(dz, w.T, operands), dw


dense.defvjp(_dense_fwd, _dense_bwd)


def dense_dot_general(x, w, dimension_numbers, precision=None, preferred_element_type=None, operands="float32"):
    """:func:`dense` behind ``lax.dot_general``'s signature, for ``flax.linen.Dense(dot_general=...)``:
    only the contraction ``nn.Dense`` makes (x's last axis with w's first, no batch axes);
    ``operands`` bound with ``functools.partial``."""
    (lhs_c, rhs_c), (lhs_b, rhs_b) = dimension_numbers
    if tuple(lhs_c) != (x.ndim - 1,) or tuple(rhs_c) != (0,) or lhs_b or rhs_b or w.ndim != 2:
        if operands != "float32":
            raise ValueError(f"dense_dot_general takes {operands} operands only for nn.Dense's contraction")
        return jax.lax.dot_general(x, w, dimension_numbers, precision, preferred_element_type)
    return dense(x, w, operands)
