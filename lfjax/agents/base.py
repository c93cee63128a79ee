"""The agent record every agent fills in, so the harness treats all alike."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import optax
from jax.flatten_util import ravel_pytree

from lfjax.config import DATA_AXIS


class UpdateMetrics(NamedTuple):
    loss: jax.Array  # [C] per-cell loss (C = 1 for backprop agents)
    q_mean: jax.Array  # [C] mean Q of the taken actions


class Agent(NamedTuple):
    """A small record of pure functions (unbatched where natural).

    ``act(params, ctx, obs[D]) -> (q [C, A], ctx')`` is one env at one step;
    ``update(params, target_params, opt_state, batch, hyper=None)`` is one
    gradient step on a sampled ``Transition`` with leaves ``[B, S, ...]``;
    ``hyper`` (:class:`lfjax.hyper.Hyper`) carries the traced lr and gamma,
    ``None`` takes them from the config.

    ``fit(params, opt_state, obs [B, D], ctx [B, ...], a [B], y [B, C], hyper=None)``
    is one gradient step of every cell (head) towards targets ``y`` that the
    caller computed (learner=pqn's Q(lambda) targets, :mod:`lfjax.learners.pqn`): the
    same local losses as ``update`` without its replay targets. ``ctx`` is the
    context h_{t-1} each sample was acted in (kept, not recomputed); the input
    a cell takes from the cell below is recomputed from ``obs`` with ``params``.
    """

    name: str
    num_cells: int  # Q heads: cells for LF/AD, 1 for DQN
    num_actions: int
    init: Callable[[jax.Array], Any]
    init_context: Callable[[], Any]  # one env's zero context (a pytree; () if none)
    act: Callable[..., tuple[jax.Array, Any]]
    init_opt: Callable[[Any], Any]
    update: Callable[..., tuple[Any, Any, UpdateMetrics]]
    context_shape: tuple[int, ...] | None  # what the replay stores with context=stored
    seq_len: int  # S of a sampled window
    num_params: int  # trainable parameters (padding excluded)
    fit: Callable[..., tuple[Any, Any, UpdateMetrics]] | None = None


def mean_over_shards(cfg, grads):
    """The gradients averaged over the run's data shards (``cfg.data_shards``; as
    they are with one): each shard's is the mean over its part of the batch, so
    their mean is the whole batch's gradient and every shard takes the same step.

    One all-reduce of all leaves flattened into one vector: on XLA CPU each
    collective costs ~70 us of rendezvous whatever its size, and a pytree's
    ``pmean`` is one per leaf (20 leaves: 1.6 ms against 0.15 flattened).
    """
    if cfg.data_shards == 1:
        return grads
    flat, unflatten = ravel_pytree(grads)
    return unflatten(jax.lax.pmean(flat, DATA_AXIS))


def make_optimizer(cfg) -> optax.GradientTransformation:
    """The optimiser's update *direction*, without the learning rate.

    ``optax.adam(lr)`` is ``scale_by_adam`` then ``scale(-lr)``; the agents
    apply ``-lr`` themselves (:func:`apply_updates`) so that ``lr`` can be a
    traced value (a hyperparameter sweep, ``lfjax.hyper``): same arithmetic.
    """
    chain = []
    if cfg.max_grad_norm > 0:
        chain.append(optax.clip_by_global_norm(cfg.max_grad_norm))
    if cfg.optimizer == "adam":
        chain.append(optax.scale_by_adam(b1=cfg.adam_b1, b2=cfg.adam_b2, eps=cfg.adam_eps))
    elif cfg.optimizer == "radam":  # PQN's (optax.radam is this, then scale(-lr))
        chain.append(optax.scale_by_radam(b1=cfg.adam_b1, b2=cfg.adam_b2, eps=cfg.adam_eps))
    elif cfg.rms_centered:
        # eps outside the sqrt, as in PyTorch's RMSprop (the MinAtar paper's).
        chain.append(optax.scale_by_stddev(decay=cfg.rms_decay, eps=cfg.rms_eps, eps_in_sqrt=False))
    else:
        chain.append(optax.scale_by_rms(decay=cfg.rms_decay, eps=cfg.rms_eps, eps_in_sqrt=False))
    return optax.chain(*chain)


def apply_updates(params, direction, lr):
    """``params - lr * direction`` (``lr`` may be traced)."""
    return jax.tree.map(lambda p, d: p + (-lr) * d, params, direction)


def count_params(tree) -> int:
    return int(sum(x.size for x in jax.tree.leaves(tree)))
