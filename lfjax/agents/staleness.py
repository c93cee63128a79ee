"""How stale a stored context is.

With ``context=stored`` a sampled transition brings the h_{t-1} the acting network
computed when it saw s_{t-1}, however many updates ago that was; ``context=burn_in``
instead runs the current network over the K steps before s_t from a zero context.
Both stand in for the context the current network would hold at s_t had it played the
whole episode. This module measures each against a long burn-in of the current network
(the reference), per replay window, so that the staleness of the one and the
truncation of the other are in the same units: the relative distance of the context
per cell, and what it does to the Q-values at s_t and to the acting head's action.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from lfjax.kernels.network import Context, NetSpec, burn_in, network_step

# the relative distance of a zero reference (an episode starting at s_t, where every
# context is zero) is 0/0: it counts as 0, which is what every mode gets right there
_EPS = 1e-12


class Drift(NamedTuple):
    """One replay window's contexts against the reference (leaves ``[L]`` per cell, or ``[]``)."""

    stored: jax.Array  # [L] ||h_stored - h_ref|| / ||h_ref|| per cell
    burn_in: jax.Array  # [L] the same for a burn-in of ``burn_len`` steps
    half: jax.Array  # [L] the same for a burn-in of half the reference's steps: its own convergence
    q_stored: jax.Array  # [L] mean over actions of |Q(s_t; h_stored) - Q(s_t; h_ref)| per cell
    q_burn_in: jax.Array  # [L]
    q_scale: jax.Array  # [L] mean over actions of |Q(s_t; h_ref)|, to read the two above against
    agree_stored: jax.Array  # [] the acting head's greedy action at s_t is the reference's
    agree_burn_in: jax.Array  # []


def _relative(h: jax.Array, ref: jax.Array) -> jax.Array:
    return jnp.linalg.norm(h - ref, axis=-1) / jnp.maximum(jnp.linalg.norm(ref, axis=-1), _EPS)


def window_drift(
    params, spec: NetSpec, act_w: jax.Array, x_seq: jax.Array, is_first: jax.Array, h_stored: jax.Array, burn_len: int
) -> Drift:
    """One window of the replay, unbatched.

    Args:
      params: the current network's parameters (either layout).
      act_w: ``[L]`` the acting head's weights over the cells' Q-values.
      x_seq: ``[K+1, D]`` the observations s_{t-K} .. s_t.
      is_first: ``[K+1]`` which of them start an episode.
      h_stored: ``[L, W_max]`` the context stored with s_t.
      burn_len: the burn-in compared (``context_len``), ``0 < burn_len < K``.

    The reference is the burn-in over all K steps before s_t; ``half`` is the one over
    the last K // 2, so that ``half`` near 0 says the reference has forgotten its zero
    start. Every context is zeroed where s_t starts an episode, as the learner does.
    """
    chex.assert_rank(x_seq, 2)
    k = x_seq.shape[0] - 1
    chex.assert_shape(is_first, (k + 1,))
    chex.assert_shape(h_stored, (spec.num_cells, spec.w_max))
    chex.assert_shape(act_w, (spec.num_cells,))
    if not 0 < burn_len < k:
        raise ValueError(f"burn_len={burn_len}: needs 0 < burn_len < {k} (the window's steps before s_t)")
    x_seq = x_seq.astype(jnp.float32)

    def last(n):  # the context after the last n steps before s_t, zero if s_t starts an episode
        h = burn_in(params, spec, x_seq[k - n : k], is_first[k - n : k]).h
        return jnp.where(is_first[k], 0.0, h)

    ref, burn, half = last(k), last(burn_len), last(k // 2)
    stored = jnp.where(is_first[k], 0.0, h_stored.astype(jnp.float32))

    def q(h):  # [L, A]
        return network_step(params, spec, Context(h=h), x_seq[k]).q

    q_ref, q_st, q_bi = q(ref), q(stored), q(burn)

    def greedy(qs):
        return jnp.argmax(act_w @ qs)

    return Drift(
        stored=_relative(stored, ref),
        burn_in=_relative(burn, ref),
        half=_relative(half, ref),
        q_stored=jnp.mean(jnp.abs(q_st - q_ref), -1),
        q_burn_in=jnp.mean(jnp.abs(q_bi - q_ref), -1),
        q_scale=jnp.mean(jnp.abs(q_ref), -1),
        agree_stored=(greedy(q_st) == greedy(q_ref)).astype(jnp.float32),
        agree_burn_in=(greedy(q_bi) == greedy(q_ref)).astype(jnp.float32),
    )


def batch_drift(params, spec: NetSpec, act_w, x_seq, is_first, h_stored, burn_len: int) -> Drift:
    """:func:`window_drift` over ``B`` windows (leading axis of ``x_seq``, ``is_first``, ``h_stored``)."""

    def one(p, x, f, h):
        return window_drift(p, spec, act_w, x, f, h, burn_len)

    return jax.vmap(one, in_axes=(None, 0, 0, 0))(params, x_seq, is_first, h_stored)
