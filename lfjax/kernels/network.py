"""A stack of L cells, one time step over it, and the recurrent context.

Parameters come in two layouts, both read by :func:`cells_of`:

- ``stacked``: one dict whose leaves carry a leading layer axis ``[L, ...]``,
  padded to the widest cell (see :mod:`lfjax.kernels.cells`): what a ``jax.vmap`` over
  the cells needs (``layer_update=vmap``);
- ``cells``: a tuple of L dicts, each cell at its own shapes: what a cell-by-cell
  update needs (``layer_update=loop|fused``). It saves the update from slicing
  the real corner out of the padding and writing it back, and its optimiser
  state holds no padding (with the input-major ``w_q``, LF's Breakout training
  went from 1,109 to 1,597 env steps/s in one sitting, benchmarks/RESULTS.md). Within one time step the
pass is sequential (cell l needs h_t^{l-1}); across time, cell l reads cell
l+1's activations from t-1 (forward connections). Every input a cell takes
from another cell, or from the past, goes through ``stop_gradient``: no
error signal crosses cells.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from lfjax.kernels.cells import CellSpec, cell_apply, init_cell, pad_cell, unpad_cell

# the input blocks that read the past (NetSpec.input_parts' names)
CONTEXT_BLOCKS = ("above_tm1", "own_tm1")


class NetSpec(NamedTuple):
    """Static (hashable) description of the stack."""

    widths: tuple[int, ...]
    obs_dim: int
    cell: CellSpec
    forward: bool = True  # h_{t-1}^{l+1} into cell l
    input_skip: bool = False  # x_t into every cell above the first
    recurrent: bool = False  # h_{t-1}^l into cell l
    context_init: str = "fan_in"  # the context rows' initial scale (lfjax.config.Config.context_init)

    @property
    def num_cells(self) -> int:
        return len(self.widths)

    @property
    def w_max(self) -> int:
        return max(self.widths)

    def input_parts(self, l: int) -> tuple[tuple[str, int], ...]:
        """The blocks of cell ``l``'s input, in order: (name, size)."""
        w, L = self.widths, self.num_cells
        parts = [("below", self.obs_dim if l == 0 else w[l - 1])]
        if self.input_skip and l > 0:
            parts.append(("x", self.obs_dim))
        if self.forward and l < L - 1:
            parts.append(("above_tm1", w[l + 1]))
        if self.recurrent:
            parts.append(("own_tm1", w[l]))
        return tuple(parts)

    def input_dim(self, l: int) -> int:
        return sum(n for _, n in self.input_parts(l))

    @property
    def has_context(self) -> bool:
        """Whether any cell's input has a block that reads the past: without, a
        sample needs no context."""
        return any(name in CONTEXT_BLOCKS for l in range(self.num_cells) for name, _ in self.input_parts(l))

    @property
    def d_in_max(self) -> int:
        return max(self.input_dim(l) for l in range(self.num_cells))


class Context(NamedTuple):
    """The carry across time: every cell's activations at t-1."""

    h: jax.Array  # [L, W_max]; zeros at an episode start


class StepOut(NamedTuple):
    h: jax.Array  # [L, W_max] activations at t
    q: jax.Array  # [L, A] every cell's Q-values (zeros if not computed)
    u: jax.Array  # [L, D_in_max] every cell's input (constants for the local loss)


def out_masks(spec: NetSpec) -> np.ndarray:
    """``[L, W_max]`` 1.0 on real units, 0.0 on padding."""
    m = np.zeros((spec.num_cells, spec.w_max), np.float32)
    for l, w in enumerate(spec.widths):
        m[l, :w] = 1.0
    return m


LAYOUTS = ("stacked", "cells")


def init_network(key: jax.Array, spec: NetSpec, layout: str = "stacked") -> dict | tuple[dict, ...]:
    """The stack's parameters in ``layout`` (the same values in either)."""
    keys = jax.random.split(key, spec.num_cells)
    cells = tuple(
        _scale_input_rows(init_cell(keys[l], spec.input_dim(l), w, spec.cell), input_row_scale(spec, l))
        for l, w in enumerate(spec.widths)
    )
    if layout == "cells":
        return cells
    if layout != "stacked":
        raise ValueError(f"layout={layout!r}; accepted: {', '.join(LAYOUTS)}")
    return stack_cells(cells, spec)


def input_row_scale(spec: NetSpec, l: int) -> np.ndarray:
    """``[D_in(l)]`` factors on the LeCun draw (std ``1/sqrt(D_in)``) of cell ``l``'s input rows.

    ``fan_in``: all ones. ``zero``: the context blocks' rows 0, the others drawn at
    the fan-in of the non-context blocks. ``block``: each of the n blocks gets
    variance ``1/(n d_b)``, so each contributes an equal share to a fresh unit.
    """
    parts = spec.input_parts(l)
    d_in = sum(n for _, n in parts)
    if spec.context_init == "fan_in":
        return np.ones((d_in,), np.float32)
    if spec.context_init == "zero":
        d_own = sum(n for name, n in parts if name not in CONTEXT_BLOCKS)
        factors = [np.full((n,), 0.0 if name in CONTEXT_BLOCKS else np.sqrt(d_in / d_own)) for name, n in parts]
    elif spec.context_init == "block":
        factors = [np.full((n,), np.sqrt(d_in / (len(parts) * n))) for _, n in parts]
    else:
        raise ValueError(f"context_init={spec.context_init!r}; accepted: fan_in, zero, block")
    return np.concatenate(factors).astype(np.float32)


def _scale_input_rows(p: dict, scale: np.ndarray) -> dict:
    """Every weight that reads the cell input ``u`` (its leading axis) times ``scale``."""
    out = dict(p)
    for name in ("w_in", "w_z1", "w_z2"):
        if name in p:
            out[name] = p[name] * scale.reshape((-1,) + (1,) * (p[name].ndim - 1))
    return out


def stack_cells(cells, spec: NetSpec) -> dict:
    """Per-cell dicts at their own shapes -> the stacked, padded layout."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *[pad_cell(p, spec.d_in_max, spec.w_max) for p in cells])


def cells_of(params, spec: NetSpec) -> list[dict]:
    """Either layout as L per-cell dicts at their own shapes."""
    if isinstance(params, tuple | list):
        return list(params)
    return [
        unpad_cell(jax.tree.map(lambda a, l=l: a[l], params), spec.input_dim(l), w) for l, w in enumerate(spec.widths)
    ]


def zero_context(spec: NetSpec) -> Context:
    return Context(h=jnp.zeros((spec.num_cells, spec.w_max), jnp.float32))


def cell_input(spec: NetSpec, l: int, x: jax.Array, below: jax.Array, h_tm1: jax.Array) -> jax.Array:
    """Cell ``l``'s input ``[D_in(l)]``: its blocks concatenated (unpadded).

    ``below`` is h_t^{l-1} (``[W_max]`` or ``[W_{l-1}]``, ignored for l = 0, which reads x).
    """
    w = spec.widths
    blocks = {
        "below": x if l == 0 else jax.lax.stop_gradient(below[: w[l - 1]]),
        "x": x,
        "above_tm1": jax.lax.stop_gradient(h_tm1[l + 1, : w[l + 1]]) if l + 1 < spec.num_cells else None,
        "own_tm1": jax.lax.stop_gradient(h_tm1[l, : w[l]]),
    }
    return jnp.concatenate([blocks[name] for name, _ in spec.input_parts(l)])


def network_step(params: dict, spec: NetSpec, ctx: Context, x: jax.Array) -> StepOut:
    """One time step through the stack, unbatched.

    Args:
      params: the cells' parameters, either layout.
      ctx: ``h [L, W_max]`` activations at t-1.
      x: ``[D]`` flattened observation at t.
    """
    chex.assert_shape(x, (spec.obs_dim,))
    chex.assert_shape(ctx.h, (spec.num_cells, spec.w_max))
    # Each cell runs at its own widths: stacked parameters are padded to the
    # widest cell, but multiplying the padding would cost up to (W_max / W_l)^2
    # for nothing. Padding is inert, so outputs are the same; they are padded
    # back for the stacked carry.
    hs, qs, us = [], [], []
    below = x
    for l, (w, p_l) in enumerate(zip(spec.widths, cells_of(params, spec), strict=True)):
        d_in = spec.input_dim(l)
        u = cell_input(spec, l, x, below, ctx.h)
        h, q = cell_apply(p_l, u, spec.cell)
        hs.append(jnp.pad(h, (0, spec.w_max - w)))
        qs.append(q)
        us.append(jnp.pad(u, (0, spec.d_in_max - d_in)))
        below = h
    return StepOut(h=jnp.stack(hs), q=jnp.stack(qs), u=jnp.stack(us))


def burn_in(params: dict, spec: NetSpec, x_seq: jax.Array, is_first: jax.Array) -> Context:
    """Run the stack over ``x_seq [K, D]`` from a zero context.

    The context is zeroed before every step that starts an episode
    (``is_first [K]``), which is the same as clamping the window at the
    episode start. Returns the context after the last step (a constant).
    """
    chex.assert_rank(x_seq, 2)
    chex.assert_shape(is_first, (x_seq.shape[0],))

    def body(ctx, inp):
        x, first = inp
        ctx = Context(h=jnp.where(first, 0.0, ctx.h))
        return Context(h=network_step(params, spec, ctx, x).h), None

    ctx, _ = jax.lax.scan(body, zero_context(spec), (x_seq, is_first))
    return Context(h=jax.lax.stop_gradient(ctx.h))
