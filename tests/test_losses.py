"""TD kernels against hand values; terminal masks, truncation bootstraps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax.kernels import losses


@pytest.mark.parametrize("jit", [False, True])
def test_targets(jit):
    f = jax.jit(losses.double_q_target) if jit else losses.double_q_target
    g = jax.jit(losses.q_learning_target) if jit else losses.q_learning_target
    q_t = jnp.array([1.0, 3.0, 2.0])
    sel = jnp.array([0.0, 0.0, 5.0])  # picks action 2
    d_live = losses.discount(0.9, jnp.bool_(False))  # truncated or running: bootstrap
    d_term = losses.discount(0.9, jnp.bool_(True))
    assert float(d_live) == pytest.approx(0.9) and float(d_term) == 0.0
    assert float(g(jnp.float32(1.0), d_live, q_t)) == pytest.approx(1 + 0.9 * 3)
    assert float(f(jnp.float32(1.0), d_live, q_t, sel)) == pytest.approx(1 + 0.9 * 2)
    assert float(g(jnp.float32(1.0), d_term, q_t)) == pytest.approx(1.0)


def test_td_loss_and_error():
    td = losses.td_error(jnp.array([0.0, 2.0]), jnp.int32(1), jnp.float32(5.0))
    assert float(td) == 3.0
    np.testing.assert_allclose(losses.td_loss(jnp.array([0.5, 3.0]), "mse"), [0.25, 9.0])
    np.testing.assert_allclose(losses.td_loss(jnp.array([0.5, -3.0]), "huber"), [0.125, 2.5])
    # the target carries no gradient
    g = jax.grad(lambda y: losses.td_error(jnp.array([0.0, 2.0]), jnp.int32(1), y))(1.0)
    assert float(g) == 0.0
