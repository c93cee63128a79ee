"""``learner=pqn``: replay-free Q(lambda) on many parallel envs (PQN, Gallici et al. 2024),
with every cell learning from its own targets.

One iteration of the learner is :func:`block` (the trainer's ``train_chunk`` runs
``blocks_per_chunk`` of them, :func:`lfjax.learners.trainer.chunk`):

1. **rollout**: ``num_envs`` envs step ``rollout_steps`` (T) steps in a
   ``lax.scan`` (:func:`lfjax.learners.rollout.rollout`), acting epsilon-greedy on the
   acting head's Q (:func:`lfjax.learners.rollout.env_step`, the replay learner's own);
   the context h_{t-1} is carried and reset to zeros at every episode start;
2. **targets**, once per rollout, with the rollout's parameters: every cell's
   Q-values of the T x E next states (the final observation where an episode
   ended, seen in the acting-time context h_t), read off the acting forwards
   where they saw that state (:func:`next_state_q`);
   :func:`cell_lambda_targets` runs Peng's Q(lambda) backward over the rollout
   **per cell from that cell's own Q-values** (cell l bootstraps on
   max_a Q^l(s_{t+1}); no target network); a terminal step does not bootstrap,
   a truncated one does, and no return runs across an episode end;
3. **epochs**: ``num_epochs`` passes, each over a fresh permutation of the
   T x E samples cut into ``num_minibatches`` minibatches; each minibatch is
   one ``Agent.fit`` step of all cells in parallel (the same per-cell local
   losses, optimiser steps and layer_update modes as the replay learner).

What a cell sees in the epochs (tested, ``tests/test_pqn.py``):

- its targets: fixed for the iteration (from step 2);
- the context h_{t-1} (cell l+1's activations at t-1 for the forward
  connection, its own with ``recurrent``): **kept from the rollout**, the
  activations the action was taken with, not recomputed;
- h_t^{l-1}, the input from the cell below: **recomputed with the current
  parameters** at every minibatch (the stack's forward over s_t), as the
  replay learner's ``context=stored`` does.

Nothing here crosses cells: the inputs are constants (``stop_gradient``) and
each cell's loss is a function of its own parameters only.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from lfjax.kernels import losses
from lfjax.learners import rollout
from lfjax.learners.rollout import BlockStats, Static, TrainState


class Samples(NamedTuple):
    """What the epochs train on, leaves ``[N, ...]`` (N = T x E) or ``[T, E, ...]``."""

    obs: jax.Array  # x_t
    context: Any  # h_{t-1} the action was taken in (the agent's context pytree)
    action: jax.Array  # a_t
    y: jax.Array  # [.., C] every cell's Q(lambda) target


def cell_lambda_targets(r_t, terminated_t, truncated_t, q_t, gamma, lambda_) -> jax.Array:
    """Every cell's Q(lambda) targets ``[T, E, C]`` over a rollout.

    ``r_t, terminated_t, truncated_t [T, E]``: what step t gave; ``q_t
    [T, E, C, A]``: every cell's Q-values of the state after step t (its final
    observation where the episode ended). Cell c's targets use only
    ``q_t[:, :, c]`` (:func:`lfjax.kernels.losses.q_lambda_returns` per env and cell).
    """
    chex.assert_rank([r_t, terminated_t, truncated_t, q_t], [2, 2, 2, 4])
    chex.assert_equal_shape([r_t, terminated_t, truncated_t])
    chex.assert_equal_shape_prefix([r_t, q_t], 2)
    discount_t = losses.discount(gamma, terminated_t)
    end_t = terminated_t | truncated_t

    def one_env_cell(r, d, q, end):  # [T], [T], [T, A], [T]
        return losses.q_lambda_returns(r, d, q, lambda_, end)

    per_cell = jax.vmap(one_env_cell, in_axes=(None, None, 1, None), out_axes=1)  # over C: [T, C]
    per_env = jax.vmap(per_cell, in_axes=(1, 1, 1, 1), out_axes=1)  # over E: [T, E, C]
    return jax.lax.stop_gradient(per_env(r_t, discount_t, q_t, end_t))


def truncation_gathers(static: Static) -> int | None:
    """How many truncated steps one env can have among a rollout's first T - 1, or
    None where that is not known (a host env): :func:`next_state_q`'s static bound.

    A gymnax env truncates only when its episode reaches ``max_steps_in_episode``
    steps (``Environment.is_truncated``), so two truncations of one env are at least
    that many steps apart.
    """
    limit = getattr(static.env.params, "max_steps_in_episode", None)
    if static.env.params is None or limit is None:
        return None
    return -(-(static.shape.acts_per_block - 1) // max(int(limit), 1))


def next_state_q(static: Static, params, ro: rollout.EnvStep) -> jax.Array:
    """Every cell's Q-values ``[T, E, C, A]`` of the state after each step of the
    rollout ``ro`` (leaves ``[T, E, ...]``), seen in its context h_t: what one forward
    over ``ro.next_obs`` in ``ro.next_context`` gives, at 1/T of its cost.

    Where step t did not end its episode, s_{t+1} in h_t is what the acting forward
    of step t + 1 saw, so its Q-values are ``ro.q[t + 1]``. What is left is
    forwarded, E states at a time: the states after the last step, and the final
    observation of a truncated step (which bootstraps on it). A terminated step's
    entry keeps the reset state's Q-values: its target does not bootstrap
    (``discount_t`` is 0 there), so they are never read. Without the bound of
    :func:`truncation_gathers` (a host env), or where it saves nothing, the whole
    forward.
    """
    agent = static.agent
    num_steps, num_envs = ro.reward.shape
    gathers = truncation_gathers(static)
    if gathers is None or gathers + 1 >= num_steps:
        forward = jax.vmap(functools.partial(rollout.q_batch, agent), in_axes=(None, 0, 0))  # over T
        return forward(params, ro.next_context, ro.next_obs)[0]

    def q_at(t, env):  # [E] step indices, one per env: the forward of those E next states
        ctx = jax.tree.map(lambda x: x[t, env], ro.next_context)
        return rollout.q_batch(agent, params, ctx, ro.next_obs[t, env])[0]

    env = jnp.arange(num_envs)
    last = jnp.full((num_envs,), num_steps - 1)
    q_next = jnp.concatenate([ro.q[1:], q_at(last, env)[None]])
    bootstraps = (ro.truncated & jnp.logical_not(ro.terminated))[:-1]  # [T - 1, E]
    rank = jnp.cumsum(bootstraps, axis=0)
    for k in range(gathers):
        hit = bootstraps & (rank == k + 1)  # each env's (k + 1)-th truncated step, if any
        t = jnp.argmax(hit, axis=0)
        found = jnp.any(hit, axis=0)[:, None, None]
        q_next = q_next.at[t, env].set(jnp.where(found, q_at(t, env), q_next[t, env]))
    return q_next


def flatten(samples: Samples) -> Samples:
    """``[T, E, ...]`` -> ``[T * E, ...]``."""
    return jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), samples)


def minibatches(key: jax.Array, samples: Samples, num_minibatches: int) -> Samples:
    """One epoch's minibatches: a permutation of the ``[N, ...]`` samples cut into
    ``[M, N / M, ...]``."""
    n = jax.tree.leaves(samples)[0].shape[0]
    if n % num_minibatches:
        raise ValueError(f"{num_minibatches} minibatches do not divide {n} samples")
    perm = jax.random.permutation(key, n)
    return jax.tree.map(lambda x: x[perm].reshape((num_minibatches, -1, *x.shape[1:])), samples)


def epochs(fit, params, opt_state, samples: Samples, key, num_epochs: int, num_minibatches: int, hyper, lr_scale):
    """``num_epochs`` x ``num_minibatches`` ``fit`` steps over ``samples [N, ...]``.

    ``lr_scale(i)`` multiplies ``hyper.lr`` at update i of this call (i from 0):
    the trainer's linear decay. Returns (params, opt_state, UpdateMetrics with
    leaves ``[K, M, C]``).
    """

    def epoch(carry, k):
        def step(carry, mb: Samples):
            params, opt_state, i = carry
            h = hyper._replace(lr=hyper.lr * lr_scale(i))
            params, opt_state, m = fit(params, opt_state, mb.obs, mb.context, mb.action, mb.y, h)
            return (params, opt_state, i + 1), m

        return jax.lax.scan(step, carry, minibatches(k, samples, num_minibatches))

    (params, opt_state, _), m = jax.lax.scan(
        epoch, (params, opt_state, jnp.int32(0)), jax.random.split(key, num_epochs)
    )
    return params, opt_state, m


def block(static: Static, ts: TrainState, t0: jax.Array) -> tuple[TrainState, BlockStats]:
    """One iteration: a rollout of ``rollout_steps`` env steps, every cell's
    Q(lambda) targets from the rollout's parameters, then ``num_epochs`` x
    ``num_minibatches`` ``Agent.fit`` steps; the block's sums for its chunk.

    ``t0`` (the block's first vectorised step) is the replay learner's write slot;
    pqn writes nothing, so it is unused here.
    """
    del t0
    cfg, agent = static.cfg, static.agent
    ts, ro, stats = rollout.rollout(static, ts, static.shape.acts_per_block)  # ro: EnvStep [T, E, ...]
    q_next = next_state_q(static, ts.params, ro)  # [T, E, C, A], the rollout's parameters
    y = cell_lambda_targets(ro.reward, ro.terminated, ro.truncated, q_next, ts.hyper.gamma, cfg.td_lambda)
    samples = flatten(Samples(obs=ro.obs, context=ro.context, action=ro.action, y=y))
    key, k_epochs = jax.random.split(ts.key)
    k_epochs = rollout.local_key(static, k_epochs)  # data shards: each permutes its own samples
    n0 = ts.num_updates
    linear = cfg.lr_decay == "linear"

    def lr_scale(i):  # i: update i of this block; the linear decay runs over the whole run's updates
        return rollout.lr_scale(static, n0 + i) if linear else jnp.float32(1.0)

    params, opt_state, m = epochs(
        agent.fit, ts.params, ts.opt_state, samples, k_epochs, cfg.num_epochs, cfg.num_minibatches, ts.hyper, lr_scale
    )
    ts = ts._replace(params=params, opt_state=opt_state, num_updates=n0 + static.shape.updates_per_block, key=key)
    stats = rollout.sum_steps(stats)
    return ts, BlockStats(*stats, jnp.sum(m.loss, (0, 1)), jnp.sum(m.q_mean, (0, 1)))
