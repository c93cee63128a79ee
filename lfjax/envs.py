"""Short env names -> gymnax environments under the chosen protocol.

The default is the MinAtar protocol (DESIGN 2) so that returns compare with
published numbers: sticky actions with probability 0.1 and no 1000-step
episode cap (Freeway keeps its own 2500-step game clock). Observations are
flattened; the step API is gymnax 1.0's ``obs, state, r, terminated,
truncated, info`` with ``info["final_observation"]`` the pre-reset obs.
Seaquest is gymnax's game on smaller entity buffers (:mod:`lfjax.seaquest`),
the same step for step and 5-8x cheaper to step (benchmarks.seaquest_ab).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import gymnax
import jax
import jax.numpy as jnp
from gymnax.wrappers import FlattenObservationWrapper, StickyActionWrapper

from lfjax.env_names import GYMNASIUM_PREFIX, GYMNAX_IDS, SHORT_NAMES, resolve_env_name
from lfjax.seaquest import CompactSeaquest, timings_are_default

__all__ = ["GYMNAX_IDS", "SHORT_NAMES", "EnvSpec", "make_env", "resolve_env_name", "reset", "step"]

# MinAtar has no episode cap; int32 time counters make this "never".
_NO_CAP = 2**31 - 1
_FREEWAY_CLOCK = 2500


class EnvSpec(NamedTuple):
    """A ready-to-step environment: gymnax env + params + static facts."""

    name: str  # gymnax id
    env: Any
    params: Any
    obs_shape: tuple[int, ...]  # unflattened (H, W, C) for MinAtar
    obs_dim: int
    num_actions: int
    minatar: bool
    obs_dtype: Any  # what the replay stores observations as


def make_env(name: str, sticky_prob: float = 0.1, max_episode_steps: int = 0) -> EnvSpec:
    gid = resolve_env_name(name)
    if gid.startswith(GYMNASIUM_PREFIX):  # stepped on the host: lfjax.host_env
        from lfjax.host_env import describe

        return EnvSpec(**describe(gid, sticky_prob, max_episode_steps))
    minatar = gid.endswith("-MinAtar")
    base, params = gymnax.make(gid)
    if gid == "Seaquest-MinAtar" and timings_are_default(params):
        base = CompactSeaquest()  # the same game, 5-8x cheaper per step (lfjax.seaquest)
    obs_shape = tuple(base.observation_space(params).shape)
    if max_episode_steps > 0:
        params = params.replace(max_steps_in_episode=max_episode_steps)
    elif minatar:
        cap = _FREEWAY_CLOCK if gid == "Freeway-MinAtar" else _NO_CAP
        params = params.replace(max_steps_in_episode=cap)
    env = base
    if sticky_prob > 0:
        env = StickyActionWrapper(env, sticky_action_prob=sticky_prob)
    env = FlattenObservationWrapper(env)
    obs_dim = 1
    for d in obs_shape:
        obs_dim *= d
    return EnvSpec(
        name=gid,
        env=env,
        params=params,
        obs_shape=obs_shape,
        obs_dim=obs_dim,
        num_actions=int(base.num_actions),
        minatar=minatar,
        obs_dtype=jnp.uint8 if minatar else jnp.float32,
    )


def on_host(spec: EnvSpec) -> bool:
    """The env steps on the host (``gymnasium:<id>``, :mod:`lfjax.host_env`): its state is
    a handle to all its envs at once, so they cannot be gathered or reordered in JAX."""
    return spec.params is None and hasattr(spec.env, "step_batch")


def _env_keys(key: jax.Array, num_envs: int) -> jax.Array:
    """``[E]`` keys: ``key`` split, or ``key`` itself when it already is one per env."""
    return key if key.ndim == 1 else jax.random.split(key, num_envs)


def reset(spec: EnvSpec, key: jax.Array, num_envs: int):
    """Vectorised reset: ``obs [E, D] float32``, batched env state (a handle for a host env).

    ``key``: one key, or one per env (``[E]``: each env's dice its own, whatever
    the batch; a host env draws its envs' seeds from ``key`` and takes one only)."""
    if on_host(spec):
        return spec.env.reset_batch(key, num_envs)
    obs, state = jax.vmap(spec.env.reset, in_axes=(0, None))(_env_keys(key, num_envs), spec.params)
    return obs.astype(jnp.float32), state


def step(spec: EnvSpec, key: jax.Array, state, action: jax.Array):
    """Vectorised step of ``E`` envs; returns gymnax 1.0's six-tuple. ``key``: one, or one per env."""
    if on_host(spec):
        return spec.env.step_batch(state, action)
    num_envs = action.shape[0]
    obs, state, reward, terminated, truncated, info = jax.vmap(spec.env.step, in_axes=(0, 0, 0, None))(
        _env_keys(key, num_envs), state, action, spec.params
    )
    return (
        obs.astype(jnp.float32),
        state,
        reward.astype(jnp.float32),
        terminated.astype(bool),
        truncated.astype(bool),
        info["final_observation"].astype(jnp.float32),
    )
