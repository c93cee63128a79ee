"""Tiny probe environments whose correct Q-values are known (for tests and
for checking an agent before a long run), in gymnax's interface.

- ``TwoStepChain``: s0 -(any action, r=0)-> s1 -(a0: r=1, a1: r=0.5)-> end.
  Q*(s1) = [1, 0.5]; Q*(s0, a) = gamma for both actions.
- ``ConstantReward``: one state, r=1 every step, never terminates, truncated
  after ``max_steps_in_episode`` steps. Q* = 1 / (1 - gamma) everywhere, but
  only if truncation bootstraps; treating it as termination gives less.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment, spaces

from lfjax.envs import EnvSpec


@struct.dataclass
class ProbeState(environment.EnvState):
    pos: jax.Array
    time: jax.Array


@struct.dataclass
class ProbeParams(environment.EnvParams):
    max_steps_in_episode: int = 5


class _Probe(environment.Environment):
    n_obs = 2

    @property
    def default_params(self) -> ProbeParams:
        return ProbeParams()

    @property
    def num_actions(self) -> int:
        return 2

    def action_space(self, params=None):
        return spaces.Discrete(2)

    def observation_space(self, params):
        return spaces.Box(0.0, 1.0, (self.n_obs,), jnp.float32)

    def get_obs(self, state, params=None, key=None):
        return jax.nn.one_hot(state.pos, self.n_obs)

    def reset_env(self, key, params):
        state = ProbeState(pos=jnp.int32(0), time=jnp.int32(0))
        return self.get_obs(state), state


class TwoStepChain(_Probe):
    def step_env(self, key, state, action, params):
        at_start = state.pos == 0
        reward = jnp.where(at_start, 0.0, jnp.where(action == 0, 1.0, 0.5))
        new = ProbeState(pos=jnp.int32(1), time=state.time + 1)
        return self.get_obs(new), new, reward, jnp.logical_not(at_start), {}

    def is_terminated(self, state, params):
        return state.time >= 2


class ConstantReward(_Probe):
    def step_env(self, key, state, action, params):
        new = ProbeState(pos=jnp.int32(0), time=state.time + 1)
        return self.get_obs(new), new, jnp.float32(1.0), jnp.bool_(False), {}

    def is_terminated(self, state, params):
        return jnp.bool_(False)


def probe_spec(env: _Probe, max_steps: int = 100) -> EnvSpec:
    params = ProbeParams(max_steps_in_episode=max_steps)
    return EnvSpec(
        name=type(env).__name__,
        env=env,
        params=params,
        obs_shape=(env.n_obs,),
        obs_dim=env.n_obs,
        num_actions=2,
        minatar=False,
        obs_dtype=jnp.float32,
    )
