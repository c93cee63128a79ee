"""Every env by short name (LunarLander through Gymnasium), vectorised, under the MinAtar protocol by default."""

import jax
import jax.numpy as jnp
import pytest

from lfjax import envs
from lfjax.config import ConfigError

NAMES = list(envs.SHORT_NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_env_steps_vectorised(name):
    spec = envs.make_env(name)
    obs, state = envs.reset(spec, jax.random.key(0), 3)
    assert obs.shape == (3, spec.obs_dim) and obs.dtype == jnp.float32
    a = jnp.zeros((3,), jnp.int32)
    obs2, state, r, term, trunc, final = envs.step(spec, jax.random.key(1), state, a)
    assert obs2.shape == final.shape == (3, spec.obs_dim)
    assert r.shape == term.shape == trunc.shape == (3,)


def test_minatar_protocol_defaults_and_switches():
    s = envs.make_env("breakout")
    assert "StickyAction" in repr(type(s.env._env))  # flatten(sticky(game))
    assert s.params.max_steps_in_episode > 10**9  # no 1000-step cap
    assert envs.make_env("freeway").params.max_steps_in_episode == 2500  # the game's clock
    g = envs.make_env("breakout", sticky_prob=0.0, max_episode_steps=1000)
    assert "StickyAction" not in repr(type(g.env._env))
    assert g.params.max_steps_in_episode == 1000
    assert envs.make_env("Seaquest-MinAtar").num_actions == 6


def test_unknown_env_names_the_choices():
    with pytest.raises(ConfigError, match="choose one of: breakout"):
        envs.resolve_env_name("pong")


def test_a_gymnax_minatar_name_gives_the_original_games_id():
    from lfjax.env_names import numpy_minatar_id

    assert numpy_minatar_id("space_invaders") == "gymnasium:MinAtar/SpaceInvaders-v1"
    with pytest.raises(ConfigError, match="'cartpole' is not a MinAtar game; accepted: breakout, asterix"):
        numpy_minatar_id("cartpole")
