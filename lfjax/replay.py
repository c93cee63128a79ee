"""Replay: a time-major ring buffer of per-env time series.

Why a time series (not a flat transition buffer): burn-in needs the ``K``
steps that preceded a sampled transition in the same env, in order. The
buffer holds ``[T, E, ...]`` (time, env); a sample is a window ``[B, S]``
with ``S = K + 1`` (burn-in) or ``S = 1`` (stored activations), drawn
uniformly over (end time, env) among windows that hold only valid data and
do not cross the write head. Episode boundaries inside a window are handled
by ``is_first`` (the context is zeroed there).

Why our own and not flashbax: flashbax's trajectory buffer stores
``[E, T, ...]`` (env-major); on XLA's CPU backend its per-step write inside
``lax.scan`` is not done in place, so each env step copies the whole buffer
(``python -m benchmarks.replay_layout`` on the 2-core CPU: ~50 ms per step
at 200k transitions, against well under 1 ms for a time-major ``.at[t].set``).

Terminal handling: ``next_obs`` is gymnax's ``info["final_observation"]``
(the pre-reset observation), and the TD target masks with ``terminated``,
never with ``done``: a truncated step bootstraps from its final observation.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

# float32, not bfloat16: XLA's CPU backend converts a bfloat16 buffer to f32 and
# back on every write (~200 ms per step at 200k transitions).
CONTEXT_DTYPE = jnp.float32


class Transition(NamedTuple):
    """One env step as stored. Sampled: every leaf gains ``[B, S]`` in front."""

    obs: jax.Array  # [D] s_t (uint8 for MinAtar)
    action: jax.Array  # [] a_t
    reward: jax.Array  # [] r_{t+1}
    terminated: jax.Array  # [] bool, true end of episode (not truncation)
    next_obs: jax.Array  # [D] s_{t+1}: the final observation if the episode ended
    is_first: jax.Array  # [] bool, s_t starts an episode (context was zero)
    context: Any  # acting-time h_{t-1} [L, W_max] (context=stored), else None


class BufferState(NamedTuple):
    data: Transition  # leaves [T, E, ...]


class Buffer(NamedTuple):
    """Pure functions over :class:`BufferState`; sizes are static.

    The write position is not part of the state: callers pass ``t``, the
    number of vectorised steps written so far, as an *unbatched* value (the
    harness derives it from its scan counters). Under ``vmap`` over seeds an
    unbatched index keeps the write a ``dynamic_update_slice`` done in place;
    a batched one becomes a scatter that XLA's CPU backend does by copying.
    """

    capacity: int  # T, time slots per env
    num_envs: int
    batch_size: int
    seq_len: int

    def init(self, item: Transition) -> BufferState:
        data = jax.tree.map(lambda x: jnp.zeros((self.capacity, self.num_envs, *x.shape), x.dtype), item)
        return BufferState(data=data)

    def add(self, state: BufferState, tr: Transition, t: jax.Array) -> BufferState:
        """Write one vectorised step (leaves ``[E, ...]``) as the ``t``-th step."""
        chex.assert_tree_shape_prefix(tr, (self.num_envs,))
        slot = t % self.capacity
        data = jax.tree.map(lambda d, x: jax.lax.dynamic_update_index_in_dim(d, x, slot, 0), state.data, tr)
        return BufferState(data=data)

    def sample(self, state: BufferState, key: jax.Array, t: jax.Array) -> Transition:
        """``batch_size`` windows of ``seq_len`` steps (leaves ``[B, S, ...]``)
        from a buffer that ``t`` steps have been written to.

        Needs ``t >= seq_len`` (the harness's warm-up guarantees it).
        """
        k_t, k_e = jax.random.split(key)
        s, b = self.seq_len, self.batch_size
        size = jnp.minimum(t, self.capacity)
        oldest = (t - size) % self.capacity
        n_windows = jnp.maximum(size - s + 1, 1)
        offset = jax.random.randint(k_t, (b,), 0, n_windows) + (s - 1)
        t_end = (oldest + offset) % self.capacity
        env = jax.random.randint(k_e, (b,), 0, self.num_envs)
        times = (t_end[:, None] - (s - 1) + jnp.arange(s)[None, :]) % self.capacity  # [B, S]
        return jax.tree.map(lambda d: d[times, env[:, None]], state.data)


def make_buffer(buffer_size: int, num_envs: int, batch_size: int, seq_len: int) -> Buffer:
    """``buffer_size`` transitions in all, ``buffer_size // num_envs`` per env."""
    return Buffer(capacity=buffer_size // num_envs, num_envs=num_envs, batch_size=batch_size, seq_len=seq_len)


def example_item(obs_dim: int, obs_dtype, context_shape: tuple[int, ...] | None) -> Transition:
    obs = jnp.zeros((obs_dim,), obs_dtype)
    return Transition(
        obs=obs,
        action=jnp.int32(0),
        reward=jnp.float32(0),
        terminated=jnp.bool_(False),
        next_obs=obs,
        is_first=jnp.bool_(False),
        context=None if context_shape is None else jnp.zeros(context_shape, CONTEXT_DTYPE),
    )
