"""Probe environments with known Q-values, learned through the full harness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax.kernels.network import Context
from lfjax.probes import ConstantReward, TwoStepChain, probe_spec
from lfjax.train import make_train, make_trainer
from tests.helpers import tiny_cfg

PROBE_CFG = dict(
    layers=(16, 16),
    num_envs=8,
    total_steps=12_000,
    learning_starts=400,
    batch_size=64,
    buffer_size=2_000,
    train_every=4,
    lr=3e-3,
    target_update_every=200,
    eps_start=1.0,
    eps_end=1.0,  # uniform behaviour: the probe's Q* does not depend on it
    sticky_prob=0.0,
    # the seed's cell: the probes check the harness's targets (bootstrapping, truncation,
    # context resets), and in this budget the LayerNorm cell approaches Q* only to ~0.17
    layer_norm=False,
)


def q_along_episode(cfg, spec, params, steps):
    """Every cell's Q at each step of the probe's deterministic observation path."""
    agent = make_trainer(cfg, spec).agent
    ctx = agent.init_context()
    obs, state = spec.env.reset(jax.random.key(0), spec.params)
    qs = []
    for _ in range(steps):
        q, ctx = agent.act(params, ctx, obs.astype(jnp.float32))
        qs.append(np.asarray(q))
        obs, state, *_ = spec.env.step(jax.random.key(1), state, 0, spec.params)
    return qs


@pytest.mark.parametrize("agent", ["lf", "dqn"])
def test_two_step_chain_q_values(agent):
    gamma = 0.9
    cfg = tiny_cfg(agent=agent, gamma=gamma, **PROBE_CFG)
    spec = probe_spec(TwoStepChain(), max_steps=100)
    out = jax.jit(make_train(cfg, spec))(jax.random.key(0))
    q0, q1 = q_along_episode(cfg, spec, out.state.params, 2)
    # Q*(s1) = [1, 0.5]; Q*(s0, .) = gamma * 1. Every cell must learn it (its own target).
    np.testing.assert_allclose(q1, np.broadcast_to([1.0, 0.5], q1.shape), atol=0.1)
    np.testing.assert_allclose(q0, np.full(q0.shape, gamma), atol=0.1)


def test_truncation_bootstraps():
    # r = 1 forever, cut every 4 steps by the time limit. Bootstrapping through
    # the truncation gives Q* = 1 / (1 - gamma) = 2 at every step; treating it as
    # a terminal would give 1 at the last step (and 1.875 at the first).
    cfg = tiny_cfg(agent="lf", gamma=0.5, **PROBE_CFG)
    spec = probe_spec(ConstantReward(), max_steps=4)
    out = jax.jit(make_train(cfg, spec))(jax.random.key(0))
    qs = q_along_episode(cfg, spec, out.state.params, 4)
    for q in qs:
        np.testing.assert_allclose(q, 2.0, atol=0.15)


def test_replay_stores_final_observation_and_terminated():
    # TwoStepChain cut after 1 step: every episode is s0 -> s1 *truncated*,
    # and auto-resets to s0. The stored next_obs must be s1 (the final obs),
    # and terminated must stay False.
    cfg = tiny_cfg(agent="lf", **dict(PROBE_CFG, total_steps=800, learning_starts=400))
    spec = probe_spec(TwoStepChain(), max_steps=1)
    t = make_trainer(cfg, spec)
    ts = t.init(jax.random.key(0))
    ts, _ = t.warmup_chunk(ts, 0)
    data = ts.buffer_state.data
    n = int(ts.env_steps) // cfg.num_envs
    np.testing.assert_array_equal(data.obs[:n, :, 0], 1.0)  # s0
    np.testing.assert_array_equal(data.next_obs[:n, :, 1], 1.0)  # s1, not the reset s0
    assert not np.any(data.terminated[:n])
    assert np.all(data.is_first[:n])
    # and with the time limit out of the way, s1 -> end is a real termination
    spec = probe_spec(TwoStepChain(), max_steps=100)
    t = make_trainer(cfg, spec)
    ts, _ = t.warmup_chunk(t.init(jax.random.key(0)), 0)
    d = ts.buffer_state.data
    from_s1 = np.asarray(d.obs[:n, :, 1]) == 1.0
    np.testing.assert_array_equal(np.asarray(d.terminated[:n]), from_s1)


def test_context_resets_at_episode_start():
    cfg = tiny_cfg(agent="lf", context="stored", **PROBE_CFG)  # the stored context, explicitly
    spec = probe_spec(TwoStepChain(), max_steps=100)
    t = make_trainer(cfg, spec)
    ts, _ = t.warmup_chunk(t.init(jax.random.key(0)), 0)
    ctx = ts.buffer_state.data.context  # stored h_{t-1}
    first = np.asarray(ts.buffer_state.data.is_first)
    n = int(ts.env_steps) // cfg.num_envs
    assert isinstance(t.agent.init_context(), Context)
    assert np.all(np.asarray(ctx)[:n][first[:n]] == 0.0)
    assert np.any(np.asarray(ctx)[:n][~first[:n]] != 0.0)
