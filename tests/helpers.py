"""Shared test fixtures: tiny configs and random sampled batches."""

import jax
import jax.numpy as jnp

from lfjax.config import make_config
from lfjax.replay import Transition


def tiny_cfg(**kw):
    base = dict(
        env="cartpole",
        layers=(6, 4, 3),
        total_steps=2000,
        learning_starts=200,
        num_envs=4,
        batch_size=8,
        buffer_size=400,
        eval_episodes=2,
        eval_max_steps=50,
        progress=False,
        preset="cpu",
    )
    base.update(kw)
    return make_config(base)


def random_batch(key, b, s, obs_dim, num_actions, ctx_shape=None):
    ks = jax.random.split(key, 6)
    return Transition(
        obs=jax.random.normal(ks[0], (b, s, obs_dim)),
        action=jax.random.randint(ks[1], (b, s), 0, num_actions),
        reward=jax.random.normal(ks[2], (b, s)),
        terminated=jax.random.bernoulli(ks[3], 0.3, (b, s)),
        next_obs=jax.random.normal(ks[4], (b, s, obs_dim)),
        is_first=jax.random.bernoulli(ks[5], 0.2, (b, s)),
        context=None if ctx_shape is None else jnp.abs(jax.random.normal(ks[5], (b, s, *ctx_shape))),
    )
