"""LF and AD cells as pure functions (DESIGN 1.1, 1.2).

One cell: ``u [..., D_in] -> (h [..., W], q [..., A])``; leading axes of ``u``
are batch axes.

Parameters may be *padded*: a network stacks its cells with a leading layer
axis, so every cell's arrays take the widest shapes (``D_in_max``,
``W_max``). Padding stays inert because (a) padded input entries are zero,
so their weight rows get zero gradient, and (b) ``out_mask`` zeroes the
padded hidden units after the nonlinearity (and the masked LayerNorm and
row standardisation ignore them), so their columns get zero gradient too.
Adam turns a zero gradient into a zero update, so padding stays zero.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from lfjax.kernels.dense import dense

LN_EPS = 1e-6  # DESIGN 1.2: LayerNorm epsilon
STD_EPS = 1e-6  # DESIGN 1.2: row standardisation of the attention weights


class CellSpec(NamedTuple):
    """Static (hashable) description of a cell's computation."""

    num_actions: int
    attention: str = "lf"  # "lf": tanh(W_q^a h + b_a); "ad": heads from u
    layer_norm: bool = False
    num_heads: int = 8
    # Q = <w, h> / sqrt(W), as in scaled dot-product attention. With LayerNorm
    # every unit of h has unit variance, so the unscaled Q of a fresh cell spreads
    # across actions with std ~0.5 sqrt(W) (6 at W=128, against 0.15 without
    # LayerNorm), and the max in the TD target turns that spread into an
    # overestimate that the bootstrap compounds (experiments/FINDINGS.md s.1).
    scaled_q: bool = False
    # Q = exp(s) <w, h> with s a learned scalar per cell (init 0). A LayerNorm cell's
    # |Q| <= ||h||_1 ~ 0.8 g W: at W = 64 that is ~51 g, below CartPole's values (~99),
    # and a cell held at that bound has tanh saturated to sign(h), so no spread is left
    # for the actions. A log-gain lets Adam (steps ~lr in s) reach a 3x range in
    # ~4k updates without the LayerNorm gains of every unit having to grow together.
    q_scale: bool = False
    # the operands of the cell's matrix products (lfjax.kernels.dense.OPERAND_DTYPES)
    matmul_dtype: str = "float32"


# ---------------------------------------------------------------------------
# init
# ---------------------------------------------------------------------------


def _lecun(key, shape, fan_in):
    return jax.random.normal(key, shape, jnp.float32) * jnp.sqrt(1.0 / fan_in)


def init_cell(key: jax.Array, d_in: int, width: int, spec: CellSpec) -> dict:
    """Unpadded parameters of one cell reading ``d_in`` inputs, ``width`` units."""
    k_in, k_a, k_b = jax.random.split(key, 3)
    a = spec.num_actions
    p = {
        "w_in": _lecun(k_in, (d_in, width), d_in),
        "b_in": jnp.zeros((width,), jnp.float32),
    }
    if spec.attention == "lf":
        # Stored input-major, [W_in, A, W_out], so that a batch of h [B, W] meets
        # it as one [B, W] x [W, A*W] matmul whose output needs no transpose;
        # drawn as [A, W_out, W_in] and transposed, so the initial values are
        # those of earlier lfjax versions.
        p["w_q"] = jnp.transpose(_lecun(k_a, (a, width, width), width), (2, 0, 1))
        p["b_q"] = jnp.zeros((a, width), jnp.float32)
    else:
        h = spec.num_heads
        p["w_z1"] = _lecun(k_a, (d_in, h, width), d_in)
        p["w_z2"] = _lecun(k_b, (d_in, h, a), d_in)
    if spec.layer_norm:
        p["ln_scale"] = jnp.ones((width,), jnp.float32)
        p["ln_bias"] = jnp.zeros((width,), jnp.float32)
    if spec.q_scale:
        p["q_log_scale"] = jnp.zeros((), jnp.float32)
    return p


def pad_cell(p: dict, d_in_max: int, w_max: int) -> dict:
    """Zero-pad one cell's arrays to the stack's widest shapes."""
    d_in, w = p["w_in"].shape
    dd, dw = d_in_max - d_in, w_max - w
    out = {
        "w_in": jnp.pad(p["w_in"], ((0, dd), (0, dw))),
        "b_in": jnp.pad(p["b_in"], (0, dw)),
    }
    if "w_q" in p:
        out["w_q"] = jnp.pad(p["w_q"], ((0, dw), (0, 0), (0, dw)))
        out["b_q"] = jnp.pad(p["b_q"], ((0, 0), (0, dw)))
    if "w_z1" in p:
        out["w_z1"] = jnp.pad(p["w_z1"], ((0, dd), (0, 0), (0, dw)))
        out["w_z2"] = jnp.pad(p["w_z2"], ((0, dd), (0, 0), (0, 0)))
    if "ln_scale" in p:
        out["ln_scale"] = jnp.pad(p["ln_scale"], (0, dw))
        out["ln_bias"] = jnp.pad(p["ln_bias"], (0, dw))
    if "q_log_scale" in p:
        out["q_log_scale"] = p["q_log_scale"]
    return out


def unpad_cell(p: dict, d_in: int, width: int) -> dict:
    """The inverse of :func:`pad_cell`: one cell's arrays at its own shapes."""
    out = {"w_in": p["w_in"][:d_in, :width], "b_in": p["b_in"][:width]}
    if "w_q" in p:
        out["w_q"] = p["w_q"][:width, :, :width]
        out["b_q"] = p["b_q"][:, :width]
    if "w_z1" in p:
        out["w_z1"] = p["w_z1"][:d_in, :, :width]
        out["w_z2"] = p["w_z2"][:d_in]
    if "ln_scale" in p:
        out["ln_scale"] = p["ln_scale"][:width]
        out["ln_bias"] = p["ln_bias"][:width]
    if "q_log_scale" in p:
        out["q_log_scale"] = p["q_log_scale"]
    return out


# ---------------------------------------------------------------------------
# apply
# ---------------------------------------------------------------------------


def _masked_moments(x: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean and (biased) variance of ``x`` over its last axis where ``mask``."""
    n = jnp.sum(mask)
    mean = jnp.sum(x * mask, axis=-1, keepdims=True) / n
    var = jnp.sum(jnp.square((x - mean) * mask), axis=-1, keepdims=True) / n
    return mean, var


def layer_norm_reference(h: jax.Array, mask: jax.Array, scale: jax.Array, bias: jax.Array) -> jax.Array:
    """:func:`layer_norm` as plain jax ops, differentiated by autodiff (the tests' reference)."""
    mean, var = _masked_moments(h, mask)
    return (h - mean) * jax.lax.rsqrt(var + LN_EPS) * scale + bias


def _sum_rows(x: jax.Array) -> jax.Array:
    """``x [..., W] -> [W]``, the sum over every leading axis, as a ``[1, N] @ [N, W]`` product."""
    x2 = x.reshape(-1, x.shape[-1])
    return (jnp.ones((1, x2.shape[0]), x.dtype) @ x2)[0]


def _row_dot(x: jax.Array, v: jax.Array) -> jax.Array:
    """``x [..., W] . v [W] -> [..., 1]`` as one ``[N, W] @ [W, 1]`` product."""
    return (x.reshape(-1, x.shape[-1]) @ v[:, None]).reshape(*x.shape[:-1], 1)


def _ln_fwd(h, mask, scale, bias):
    n = jnp.sum(mask)
    mean = _row_dot(h, mask) / n
    centred = h - mean
    var = _row_dot(jnp.square(centred), mask) / n
    rstd = jax.lax.rsqrt(var + LN_EPS)
    x_hat = centred * rstd
    return x_hat * scale + bias, (x_hat, rstd, mask, scale)


def _ln_bwd(res, dy):
    x_hat, rstd, mask, scale = res
    n = jnp.sum(mask)
    d_xhat = dy * scale
    ones = jnp.ones_like(mask)
    # d h_k = rstd (d_xhat_k - m_k/n sum_j d_xhat_j - m_k x_hat_k/n sum_j d_xhat_j x_hat_j)
    dh = rstd * (d_xhat - mask * (_row_dot(d_xhat, ones) + x_hat * _row_dot(d_xhat * x_hat, ones)) / n)
    return dh, jnp.zeros_like(mask), _sum_rows(dy * x_hat), _sum_rows(dy)


@jax.custom_vjp
def layer_norm(h: jax.Array, mask: jax.Array, scale: jax.Array, bias: jax.Array) -> jax.Array:
    """LayerNorm over the valid units only (``mask`` 1 where a unit exists).

    ``h [..., W]``, ``mask``, ``scale``, ``bias [W]``. The same function as
    :func:`layer_norm_reference` to float rounding, with its every sum written as a
    matrix product: XLA CPU ran the autodiff backward's sums (over the batch for
    ``scale`` and ``bias``, over the units for ``h``) as YNNPACK reductions that took
    30-190 us each where a product of the same size takes ~2 us
    (``python -m benchmarks.chunk_trace``, issue 15). ``mask`` gets no gradient.
    """
    return _ln_fwd(h, mask, scale, bias)[0]


layer_norm.defvjp(_ln_fwd, _ln_bwd)


@jax.custom_vjp
def head_weights(z2: jax.Array, z1: jax.Array) -> jax.Array:
    """AD's per-sample attention weights ``sum_h z2[h, a] z1[h, w]``: ``z2 [..., H, A]``,
    ``z1 [..., H, W]`` -> ``[..., A, W]``.

    The same function as ``jnp.einsum("...ha,...hw->...aw", z2, z1)`` to float rounding
    (the order of the sum over the heads). That einsum is a batched matmul, one tiny
    ``[A, H] x [H, W]`` product per sample, which XLA CPU ran at 100-300 us for a
    128-sample batch; the same sum as a broadcast product and a reduction over the heads
    (two fused ops in an AD update's trace) is 2.0-3.8x faster at AD's shapes
    (``python -m benchmarks.head_weights``). The backward's two contractions (over
    the actions, over the units) stay einsums: there the batched dots measured
    faster than the broadcast forms.
    """
    return jnp.sum(z2[..., :, :, None] * z1[..., :, None, :], axis=-3)


def _head_weights_fwd(z2, z1):
    return head_weights(z2, z1), (z2, z1)


def _head_weights_bwd(res, g):
    z2, z1 = res
    return jnp.einsum("...aw,...hw->...ha", g, z1), jnp.einsum("...aw,...ha->...hw", g, z2)


head_weights.defvjp(_head_weights_fwd, _head_weights_bwd)


def standardise_rows(w: jax.Array, mask: jax.Array) -> jax.Array:
    """Each row of ``w [A, W]`` to zero mean, unit std over the valid units."""
    mean, var = _masked_moments(w, mask)
    return (w - mean) / (jnp.sqrt(var) + STD_EPS)


def cell_apply(p: dict, u: jax.Array, spec: CellSpec, out_mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """One cell at one time step, for one input or a batch of them.

    Args:
      p: the cell's parameters (padded or not).
      u: ``[..., D_in]`` the cell's input, already concatenated (and zero-padded);
        leading axes are batch axes.
      spec: static cell description.
      out_mask: ``[W]`` 1.0 for real units, 0.0 for padding; None = all real.

    Returns:
      h: ``[..., W]`` hidden activations; q: ``[..., A]`` this cell's Q-values.

    Every matmul is :func:`lfjax.kernels.dense.dense` (its weight gradient on
    XLA CPU's fast path); a batch is taken natively, so that one ``[B, D]`` input
    makes one such matmul.
    """
    d_in, width = p["w_in"].shape
    chex.assert_axis_dimension(u, -1, d_in)
    batch = u.shape[:-1]
    mask = jnp.ones((width,), jnp.float32) if out_mask is None else out_mask
    chex.assert_shape(mask, (width,))

    h = jax.nn.relu(dense(u, p["w_in"], spec.matmul_dtype) + p["b_in"])
    if spec.layer_norm:
        h = layer_norm(h, mask, p["ln_scale"], p["ln_bias"])
    h = h * mask

    if spec.attention == "lf":
        # One tanh layer per action: w_a = tanh(W_q^a h + b_a); Q_a = <w_a, h>.
        # As one [W_in] x [W_in, A*W_out] matmul: then the gradient of w_q comes out
        # in w_q's own layout, where the 3-D einsum's came out transposed, so Adam
        # read it strided and a transposed copy of w_q was made every update
        # (python -m benchmarks.profile_update; same numbers to float rounding).
        n_a, w_out = p["w_q"].shape[1:]
        w = jnp.tanh(
            dense(h, p["w_q"].reshape(width, n_a * w_out), spec.matmul_dtype).reshape(*batch, n_a, w_out) + p["b_q"]
        )
    else:
        # AD: per-head query/key from the cell input; W = z2^T z1 summed over heads.
        # (as 2-D matmuls, for the gradient's layout: see the LF heads above)
        _, n_h, w_z = p["w_z1"].shape
        z1 = dense(u, p["w_z1"].reshape(d_in, n_h * w_z), spec.matmul_dtype).reshape(*batch, n_h, w_z)
        z2 = dense(u, p["w_z2"].reshape(d_in, n_h * spec.num_actions), spec.matmul_dtype).reshape(
            *batch, n_h, spec.num_actions
        )
        w = jnp.tanh(standardise_rows(head_weights(z2, z1), mask))
    q = jnp.einsum("...aw,...w->...a", w * mask, h)
    if spec.scaled_q:
        q = q * jax.lax.rsqrt(jnp.sum(mask))
    if spec.q_scale:
        q = q * jnp.exp(p["q_log_scale"])
    chex.assert_shape(q, (*batch, spec.num_actions))
    return h, q
