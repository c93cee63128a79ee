"""The replay buffer: sampled windows are whole, in order, and never cross the write head."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax.kernels import replay


def _step(t: int, num_envs: int) -> replay.Transition:
    """Vectorised step ``t``: every leaf encodes (t, env) so a sample says where it came from."""
    e = jnp.arange(num_envs)
    code = (100 * t + e).astype(jnp.float32)
    return replay.Transition(
        obs=jnp.stack([code, -code], axis=-1),  # [E, 2]
        action=(100 * t + e).astype(jnp.int32),
        reward=code,
        terminated=(t + e) % 3 == 0,
        next_obs=jnp.stack([code + 1, code], axis=-1),
        is_first=(t + e) % 4 == 0,
        context=jnp.broadcast_to(code[:, None, None], (num_envs, 2, 3)),
    )


def _fill(buf: replay.Buffer, steps: int) -> replay.BufferState:
    state = buf.init(jax.tree.map(lambda x: x[0], _step(0, buf.num_envs)))
    for t in range(steps):
        state = buf.add(state, _step(t, buf.num_envs), t)
    return state


@pytest.mark.parametrize("jit", [False, True])
def test_sample_windows_are_consecutive_steps_of_one_env_and_skip_overwritten_data(jit):
    buf = replay.Buffer(capacity=5, num_envs=3, batch_size=256, seq_len=3)
    t = 12  # wrapped: slots hold steps 7..11
    sample = jax.jit(buf.sample) if jit else buf.sample
    s = sample(_fill(buf, t), jax.random.key(0), jnp.int32(t))
    step, env = np.asarray(s.action) // 100, np.asarray(s.action) % 100  # [B, S]
    assert step.shape == (256, 3)
    np.testing.assert_array_equal(np.diff(step, axis=1), 1)  # consecutive in time
    assert np.all(env == env[:, :1])  # one env per window
    assert step.min() >= 7 and step.max() <= 11
    assert set(step[:, -1]) == {9, 10, 11}  # every valid window end is drawn
    np.testing.assert_array_equal(np.asarray(s.obs[..., 0]), np.asarray(s.action).astype(np.float32))


@pytest.mark.parametrize("t", [9, 40])  # filling, and wrapped
def test_mean_age_is_the_sampled_windows_mean_distance_from_the_write_head(t):
    buf = replay.Buffer(capacity=20, num_envs=2, batch_size=20_000, seq_len=3)
    s = buf.sample(_fill(buf, t), jax.random.key(1), jnp.int32(t))
    age = (t - 1) - np.asarray(s.action[:, -1]) // 100
    assert age.min() == 0 and age.max() == min(t, 20) - 3
    assert abs(age.mean() - buf.mean_age(t)) < 0.1
