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

import jax


@jax.custom_vjp
def dense(x: jax.Array, w: jax.Array) -> jax.Array:
    """``x [..., D] @ w [D, N] -> [..., N]``."""
    return x @ w


def _dense_fwd(x, w):
    return x @ w, (x, w)


def _dense_bwd(res, dz):
    x, w = res
    x2 = x.reshape(-1, x.shape[-1])
    dw = jax.lax.optimization_barrier(x2.T) @ dz.reshape(-1, dz.shape[-1])
    return dz @ w.T, dw


dense.defvjp(_dense_fwd, _dense_bwd)


def dense_dot_general(x, w, dimension_numbers, precision=None, preferred_element_type=None):
    """:func:`dense` behind ``lax.dot_general``'s signature, for ``flax.linen.Dense(dot_general=...)``:
    only the contraction ``nn.Dense`` makes (x's last axis with w's first, no batch axes)."""
    (lhs_c, rhs_c), (lhs_b, rhs_b) = dimension_numbers
    if tuple(lhs_c) != (x.ndim - 1,) or tuple(rhs_c) != (0,) or lhs_b or rhs_b or w.ndim != 2:
        return jax.lax.dot_general(x, w, dimension_numbers, precision, preferred_element_type)
    return dense(x, w)
