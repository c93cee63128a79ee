"""Shared test fixtures: tiny configs, random sampled batches, CLI runs in subprocesses."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp

from lfjax.config import make_config
from lfjax.drivers.sharding import with_collective_timeout
from lfjax.kernels.replay import Transition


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
        # the published wiring (the classic cpu preset drops the context): the tests on
        # cartpole exercise the context (forward connections, and AD's recurrence)
        forward_connections=True,
        recurrent=kw.get("agent", "lf") == "ad",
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


# ---- CLI runs in subprocesses (the device count is fixed when XLA starts) ----


def cli_env(devices=None, **extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", **extra)
    env.pop("XLA_FLAGS", None)  # also the suite's -O0 (conftest): these check float order as users compile
    if devices:
        # as lfjax's own split of the CPU does (drivers.sharding.split_cpu)
        env["XLA_FLAGS"] = with_collective_timeout(f"--xla_force_host_platform_device_count={devices}")
    return env


def cli_train(args, env, timeout=600):
    return subprocess.Popen(
        [sys.executable, "-m", "lfjax.train", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def cli_check(proc, timeout=600):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    return out
