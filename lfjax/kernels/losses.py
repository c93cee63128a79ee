"""TD targets and losses: small unbatched kernels (rlax style).

Names are time-indexed: ``q_tm1`` are the Q-values of the state the action
``a_tm1`` was taken in; ``r_t`` and ``discount_t`` come with the next state,
whose Q-values are ``q_t``. ``discount_t = gamma * (1 - terminated_t)``: a
truncated step still bootstraps.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def discount(gamma: float, terminated_t: jax.Array) -> jax.Array:
    """``gamma * (1 - terminated)``; never masks on ``done`` (truncation bootstraps)."""
    return gamma * (1.0 - terminated_t.astype(jnp.float32))


def q_learning_target(r_t: jax.Array, discount_t: jax.Array, q_t: jax.Array) -> jax.Array:
    """``r_t + discount_t * max_a q_t[a]``; ``q_t [A]`` from the target net."""
    chex.assert_rank([r_t, discount_t, q_t], [0, 0, 1])
    return r_t + discount_t * jnp.max(q_t)


def double_q_target(r_t: jax.Array, discount_t: jax.Array, q_t_value: jax.Array, q_t_selector: jax.Array) -> jax.Array:
    """``r_t + discount_t * q_t_value[argmax q_t_selector]`` (van Hasselt et al.)."""
    chex.assert_rank([r_t, discount_t, q_t_value, q_t_selector], [0, 0, 1, 1])
    chex.assert_equal_shape([q_t_value, q_t_selector])
    return r_t + discount_t * q_t_value[jnp.argmax(q_t_selector)]


def td_error(q_tm1: jax.Array, a_tm1: jax.Array, target_tm1: jax.Array) -> jax.Array:
    """``target - q_tm1[a_tm1]`` with the target held constant."""
    chex.assert_rank([q_tm1, a_tm1, target_tm1], [1, 0, 0])
    # A one-hot product, not q_tm1[a_tm1]: batched, an index is a gather whose
    # gradient is a scatter; the product is elementwise and fuses. Same value.
    q_taken = jnp.sum(q_tm1 * jax.nn.one_hot(a_tm1, q_tm1.shape[0], dtype=q_tm1.dtype))
    return jax.lax.stop_gradient(target_tm1) - q_taken


def td_loss(td: jax.Array, kind: str) -> jax.Array:
    """Elementwise loss of a TD error: ``mse`` = td^2, ``huber`` = smooth L1 (delta 1)."""
    if kind == "mse":
        return jnp.square(td)
    if kind == "huber":
        abs_td = jnp.abs(td)
        return jnp.where(abs_td <= 1.0, 0.5 * jnp.square(td), abs_td - 0.5)
    raise ValueError(f"loss={kind!r}; accepted: mse, huber")


def lambda_returns(r_t: jax.Array, discount_t: jax.Array, v_t: jax.Array, lambda_t: jax.Array) -> jax.Array:
    """λ-returns over one time series ``[T]``, computed backward (rlax's convention).

    ``G_t = r_t + discount_t * ((1 - lambda_t) * v_t + lambda_t * G_{t+1})``, where
    ``v_t`` is the value of the state after step t (the state ``r_t`` and
    ``discount_t`` come with) and the series bootstraps at its end:
    ``G_{T-1} = r_{T-1} + discount_{T-1} * v_{T-1}``. ``lambda_t`` is a scalar or
    ``[T]``; ``lambda_t = 0`` at a step cuts the return there (one-step target),
    which is how an episode end inside the series is handled (see
    :func:`q_lambda_returns`).
    """
    chex.assert_rank([r_t, discount_t, v_t], 1)
    chex.assert_equal_shape([r_t, discount_t, v_t])
    lambda_t = jnp.broadcast_to(jnp.asarray(lambda_t, v_t.dtype), v_t.shape)

    def body(g, inp):
        r, d, v, lam = inp
        g = r + d * ((1.0 - lam) * v + lam * g)
        return g, g

    _, g = jax.lax.scan(body, v_t[-1], (r_t, discount_t, v_t, lambda_t), reverse=True)
    return g


def q_lambda_returns(
    r_t: jax.Array, discount_t: jax.Array, q_t: jax.Array, lambda_: float | jax.Array, episode_end_t: jax.Array
) -> jax.Array:
    """Peng's Q(λ) targets ``[T]`` of one env's rollout, as PQN computes them.

    ``q_t [T, A]`` are the Q-values of the state after each step (for a step
    that ended an episode: of its final observation, not of the reset one);
    ``discount_t = gamma * (1 - terminated_t)``; ``episode_end_t`` is
    terminated or truncated. The return never runs across an episode end: there
    ``lambda`` is 0, so a terminal step's target is ``r_t`` and a truncated
    step's is ``r_t + gamma * max_a q_t`` (truncation bootstraps). With
    ``lambda_ = 0`` this is the one-step Q-learning target at every step.
    """
    chex.assert_rank([r_t, discount_t, q_t, episode_end_t], [1, 1, 2, 1])
    chex.assert_equal_shape_prefix([r_t, discount_t, q_t, episode_end_t], 1)
    lambda_t = lambda_ * (1.0 - episode_end_t.astype(q_t.dtype))
    return lambda_returns(r_t, discount_t, jnp.max(q_t, axis=-1), lambda_t)
