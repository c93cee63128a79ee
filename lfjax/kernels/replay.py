"""Replay: a time-major ring buffer of per-env time series.

Why a time series (not a flat transition buffer): burn-in needs the ``K``
steps that preceded a sampled transition in the same env, in order. The
buffer holds ``[T, E, ...]`` (time, env); a sample is a window ``[B, S]``
with ``S = K + 1`` (burn-in) or ``S = 1`` (stored activations), drawn
uniformly over (end time, env) among windows that hold only valid data and
do not cross the write head. Episode boundaries inside a window are handled
by ``is_first`` (the context is zeroed there).

Why our own and not flashbax: flashbax's trajectory buffer is env-major
(``[E, T, ...]``). The CLI's chunk functions do not donate their input state
(the driver keeps the pre-chunk state for a Ctrl-C checkpoint), and without
donation XLA's CPU backend copied an env-major buffer on every in-scan write:
``python -m benchmarks.replay_layout --no-donate`` measured 32-55 ms per step
at 200k transitions (flashbax 18-58 ms; two runs) against 7.5-15 ms for the
time-major layout (one copy per call, amortised over 50 steps). With
donation every layout writes in ~0.03 ms (the same benchmark without the
flag), so donating the state is the next speed-up to take.

Terminal handling: ``next_obs`` is gymnax's ``info["final_observation"]``
(the pre-reset observation), and the TD target masks with ``terminated``,
never with ``done``: a truncated step bootstraps from its final observation.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

# float32, not bfloat16: in a first measurement (not donated, batched index) a
# bfloat16 buffer cost ~200 ms per write at 200k transitions on XLA CPU.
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
    harness derives it from its scan counters), so that under ``vmap`` over
    seeds the write stays a ``dynamic_update_slice`` rather than a batched
    scatter (measured a little faster: benchmarks.replay_layout).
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

        def gather(data):
            return jax.tree.map(lambda d: d[times, env[:, None]], data)

        # The gather runs inside a conditional (its predicate always holds) only
        # to keep it a computation of its own. Otherwise XLA CPU may fuse the
        # replay write that precedes it into the gather, computing the write
        # twice, and then copies the whole written leaf to keep both versions,
        # twice per block: with the MinAtar DQN (one update per env step) that was
        # the 40 MB obs leaf, and a step took 4.0 ms instead of 0.96 (benchmarks/NOTES.md).
        def nothing(data):
            return jax.tree.map(jnp.zeros_like, jax.eval_shape(gather, data))

        return jax.lax.cond(t > 0, gather, nothing, state.data)

    def mean_age(self, t: int) -> float:
        """How many vectorised steps before the newest one a sampled window ends, on
        average, once ``t`` steps are written: the end is uniform over the last
        ``min(t, T) - S + 1`` steps, so the mean is ``(min(t, T) - S) / 2``. With
        ``context=stored`` it is how old a sampled context is (the acting net's at write)."""
        return max(min(t, self.capacity) - self.seq_len, 0) / 2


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
