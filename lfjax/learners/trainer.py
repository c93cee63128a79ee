"""The training harness: ``make_train(config) -> train(key)``.

Structure of a run (all static, decided from the config before tracing)::

    run   = warm-up chunks (acting only, filling the replay) + train chunks
    chunk = blocks_per_chunk blocks      -> one metrics row        (chunk)
    block = acts_per_block vectorised env steps, then updates_per_block updates
            (replay_block = act_block + update_block)

With ``learner=pqn`` (:mod:`lfjax.learners.pqn`) a block is one rollout of
``rollout_steps`` vectorised steps and its epochs of minibatch updates
(:func:`lfjax.learners.pqn.block`), with no replay, no target network and no warm-up;
the env step and the evaluation (:mod:`lfjax.learners.rollout`), the chunk, its metrics
and the CLI's driver are the same.

Every piece is a module-level pure function of a :class:`lfjax.learners.rollout.Static`
(what is fixed before tracing, built once per config) and the traced state;
:func:`make_trainer` only binds them into a :class:`Trainer`.

The update schedule is part of the loop structure rather than a traced
``lax.cond``: under ``vmap`` over seeds a ``cond`` would run both branches.

``train(key)`` runs the whole thing as one ``lax.scan`` per phase, pure, so
``jax.jit(jax.vmap(train))(keys)`` is a seed sweep. :mod:`lfjax.drivers.driver` drives
the same chunk functions one chunk per call (for the CLI and the benchmarks),
which gives progress, metrics written as they come and checkpoints, with the
same result as ``train`` for the same key.

``lfjax.train`` re-exports this module and is the ``python -m lfjax.train``
entry; the trainer itself imports nothing of the CLI.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from lfjax import envs
from lfjax.agents import Agent, UpdateMetrics
from lfjax.config import Config, RunShape
from lfjax.hyper import Hyper, from_config, seed_keys
from lfjax.kernels import replay
from lfjax.learners import pqn
from lfjax.learners.rollout import (
    BlockStats,
    EnvStep,
    EvalResult,
    Static,
    StepStats,
    TrainState,
    activation_norm,
    broadcast,
    env_step,
    epsilon_greedy,
    evaluate,
    gather_shards,
    linear_epsilon,
    local_key,
    lr_scale,
    make_static,
    policy_heads,
    sum_steps,
)

__all__ = [
    "TRAIN_RETURN_FRACTION",
    "BlockStats",
    "ChunkMetrics",
    "EnvStep",
    "EvalResult",
    "SeedBatched",
    "Static",
    "StepStats",
    "TrainOutput",
    "TrainState",
    "Trainer",
    "act_block",
    "act_step",
    "activation_norm",
    "chunk",
    "epsilon_greedy",
    "init_state",
    "linear_epsilon",
    "make_static",
    "make_train",
    "make_trainer",
    "policy_heads",
    "replay_block",
    "seed_batched",
    "seed_keys",
    "split_run_key",
    "tail_return",
    "update_block",
    "update_step",
]


class ChunkMetrics(NamedTuple):
    """One metrics row (per seed); NaN where nothing happened in the chunk."""

    env_steps: jax.Array  # [] at the end of the chunk
    episodes: jax.Array  # [] episodes completed in the chunk
    return_mean: jax.Array  # [] mean return of those episodes
    length_mean: jax.Array  # []
    epsilon: jax.Array  # [] at the end of the chunk
    loss: jax.Array  # [C] mean per-cell loss over the chunk's updates
    q_mean: jax.Array  # [C] mean per-cell Q of the taken actions
    # [C] largest L2 norm of a cell's acting-time activations h_t^l over the chunk's
    # steps and envs: the forward-in-time loop's gain shows here before a loss blows
    # up (NaN for agents without activations carried in time: dqn)
    h_norm: jax.Array


class TrainOutput(NamedTuple):
    state: TrainState
    metrics: ChunkMetrics  # leaves [num_chunks, ...]
    eval: EvalResult


class Trainer(NamedTuple):
    """The pieces of a run; every function is pure and unbatched over seeds."""

    cfg: Config
    shape: RunShape
    env: envs.EnvSpec
    agent: Agent
    head_names: tuple[str, ...]  # evaluation heads; the first is the acting policy
    heads: np.ndarray  # [P, C] weights over cells' Q-values per head
    init: Any  # (key, hyper=None) -> TrainState; hyper None: the config's values
    warmup_chunk: Any  # (TrainState, chunk index) -> (TrainState, ChunkMetrics)
    train_chunk: Any
    evaluate: Any  # (params, key) -> EvalResult


# ---------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------


TRAIN_RETURN_FRACTION = 0.05  # the paper's metric: training episodes of the last 5% of steps


def tail_return(episodes, return_mean, fraction: float = TRAIN_RETURN_FRACTION):
    """Mean return of the training episodes completed in the last ``fraction`` of
    the chunks (the paper's curves: training returns, epsilon at its floor).

    ``episodes``, ``return_mean``: ``[..., T]`` per-chunk counts and means (NaN
    where a chunk completed none). Episodes weigh equally, not chunks. NaN if
    the tail completed no episode. Works on numpy and jax arrays.
    """
    xp = jnp if isinstance(episodes, jax.Array) else np
    n_tail = max(1, int(np.ceil(fraction * episodes.shape[-1])))
    n = episodes[..., -n_tail:].astype(xp.float32)
    total = xp.sum(xp.where(n > 0, xp.nan_to_num(return_mean[..., -n_tail:]) * n, 0.0), -1)
    count = xp.sum(n, -1)
    return xp.where(count > 0, total / xp.maximum(count, 1.0), xp.nan)


# ---------------------------------------------------------------------------
# The run's state
# ---------------------------------------------------------------------------


def init_state(static: Static, key: jax.Array, hyper: Hyper | None = None) -> TrainState:
    """A fresh run: parameters, optimiser state, ``E`` reset envs with zero contexts;
    an empty replay and target network for the replay learner (``()`` for pqn).
    ``hyper`` None: the config's values (:func:`lfjax.hyper.from_config`)."""
    cfg, agent, n_env = static.cfg, static.agent, static.local_envs
    use_replay = cfg.learner == "replay"
    k_param, k_env, k_run = jax.random.split(key, 3)
    params = agent.init(k_param)  # the same on every data shard: one set of parameters
    obs, env_state = envs.reset(static.env, local_key(static, k_env), n_env)
    item = replay.example_item(static.env.obs_dim, static.env.obs_dtype, agent.context_shape)
    return TrainState(
        params=params,
        target_params=params if use_replay else (),  # pqn: no target network
        opt_state=agent.init_opt(params),
        buffer_state=static.buffer.init(item) if use_replay else (),  # pqn: no replay
        env_state=env_state,
        obs=obs,
        context=broadcast(agent.init_context(), n_env),
        is_first=jnp.ones((n_env,), bool),
        ep_return=jnp.zeros((n_env,), jnp.float32),
        ep_length=jnp.zeros((n_env,), jnp.int32),
        env_steps=jnp.int32(0),
        num_updates=jnp.int32(0),
        key=k_run,
        hyper=from_config(cfg) if hyper is None else jax.tree.map(jnp.float32, hyper),
    )


# ---------------------------------------------------------------------------
# The replay learner: act_block (env steps into the replay) + update_block
# ---------------------------------------------------------------------------


def act_step(static: Static, ts: TrainState, t: jax.Array) -> tuple[TrainState, StepStats]:
    """One env step (:func:`lfjax.learners.rollout.env_step`) written to the replay as its
    ``t``-th vectorised step (``t`` unbatched: the write stays a slice under vmap)."""
    env, stored = static.env, static.agent.context_shape is not None
    buffer_state = ts.buffer_state
    ts, s, stats = env_step(static, ts)
    tr = replay.Transition(
        obs=s.obs.astype(env.obs_dtype),
        action=s.action,
        reward=s.reward,
        terminated=s.terminated,
        next_obs=s.next_obs.astype(env.obs_dtype),
        is_first=s.is_first,
        # context=stored: the acting-time h_{t-1}, so an update needs no burn-in
        context=s.context.h.astype(replay.CONTEXT_DTYPE) if stored else None,
    )
    return ts._replace(buffer_state=static.buffer.add(buffer_state, tr, t)), stats


def act_block(static: Static, ts: TrainState, t0: jax.Array) -> tuple[TrainState, StepStats]:
    """``acts_per_block`` env steps written to the replay as steps ``t0, t0 + 1, ...``
    (``t0 []`` unbatched int): the state after and the block's summed StepStats."""
    chex.assert_shape(t0, ())
    ts_acts = t0 + jnp.arange(static.shape.acts_per_block)
    ts, stats = jax.lax.scan(functools.partial(act_step, static), ts, ts_acts)
    return ts, sum_steps(stats)


def update_step(static: Static, ts: TrainState, t_written: jax.Array) -> tuple[TrainState, UpdateMetrics]:
    """One ``agent.update`` on a batch sampled from the replay's first ``t_written``
    steps (``lr_decay=linear``: lr scaled by :func:`lfjax.learners.rollout.lr_scale`);
    UpdateMetrics leaves ``[C]``."""
    key, k_sample = jax.random.split(ts.key)
    batch = static.buffer.sample(ts.buffer_state, local_key(static, k_sample), t_written)
    hyper = ts.hyper
    if static.cfg.lr_decay == "linear":
        hyper = hyper._replace(lr=hyper.lr * lr_scale(static, ts.num_updates))
    params, opt_state, m = static.agent.update(ts.params, ts.target_params, ts.opt_state, batch, hyper)
    ts = ts._replace(params=params, opt_state=opt_state, num_updates=ts.num_updates + 1, key=key)
    return ts, m


def update_block(
    static: Static, ts: TrainState, t_written: jax.Array, steps_before: jax.Array
) -> tuple[TrainState, jax.Array, jax.Array]:
    """``updates_per_block`` updates on the replay's first ``t_written`` steps, then
    the target network synced if the block crossed a multiple of
    ``target_update_every`` env steps (since ``steps_before``, the env steps at the
    block's start): ``(state, loss_sum [C], q_sum [C])``."""
    every = static.cfg.target_update_every
    written = jnp.full((static.shape.updates_per_block,), t_written)
    ts, m = jax.lax.scan(functools.partial(update_step, static), ts, written)
    losses, qs = jnp.sum(m.loss, 0), jnp.sum(m.q_mean, 0)
    sync = (ts.env_steps // every) > (steps_before // every)
    target = jax.tree.map(lambda p, t: jnp.where(sync, p, t), ts.params, ts.target_params)
    return ts._replace(target_params=target), losses, qs


def replay_block(static: Static, with_updates: bool, ts: TrainState, t0: jax.Array) -> tuple[TrainState, BlockStats]:
    """One replay-learner block from vectorised step ``t0`` (unbatched): the acting
    block, then (``with_updates``; the warm-up has none) the update block on all
    that has been written."""
    steps_before = ts.env_steps
    ts, stats = act_block(static, ts, t0)
    if with_updates:
        ts, losses, qs = update_block(static, ts, t0 + static.shape.acts_per_block, steps_before)
    else:
        losses = qs = jnp.zeros((static.agent.num_cells,), jnp.float32)
    return ts, BlockStats(*stats, losses, qs)


# ---------------------------------------------------------------------------
# A chunk: blocks_per_chunk blocks of either learner -> one metrics row
# ---------------------------------------------------------------------------

Block = Callable[[TrainState, jax.Array], tuple[TrainState, BlockStats]]


def chunk(
    static: Static, block: Block, with_updates: bool, ts: TrainState, index: jax.Array
) -> tuple[TrainState, ChunkMetrics]:
    """Chunk number ``index`` of the run (an unbatched int: vmap with in_axes None):
    ``blocks_per_chunk`` calls ``block(ts, t0)``, ``t0`` each block's first
    vectorised step in the run; their sums -> one ChunkMetrics row (per-cell leaves
    ``[C]``; loss and q_mean NaN without updates)."""
    shape, num_cells = static.shape, static.agent.num_cells
    t0 = index * shape.blocks_per_chunk * shape.acts_per_block
    block_t0 = t0 + shape.acts_per_block * jnp.arange(shape.blocks_per_chunk)
    ts, b = jax.lax.scan(block, ts, block_t0)  # BlockStats [blocks_per_chunk, ...]
    # data shards: the counts and sums of every shard's envs, the mean of the shards'
    # losses (each a mean over its part of the batch); once per chunk, not per update
    g = gather_shards(static, b)
    b = BlockStats(
        return_sum=g.return_sum.sum(0),
        episodes=g.episodes.sum(0),
        length_sum=g.length_sum.sum(0),
        h_norm=g.h_norm.max(0),
        loss_sum=g.loss_sum.mean(0),
        q_sum=g.q_sum.mean(0),
    )
    n_ep_total = jnp.sum(b.episodes)
    n_upd_total = shape.blocks_per_chunk * shape.updates_per_block
    nan = jnp.float32(jnp.nan)
    safe = jnp.maximum(n_ep_total, 1)
    metrics = ChunkMetrics(
        env_steps=ts.env_steps,
        episodes=n_ep_total,
        return_mean=jnp.where(n_ep_total > 0, jnp.sum(b.return_sum) / safe, nan),
        length_mean=jnp.where(n_ep_total > 0, jnp.sum(b.length_sum) / safe, nan),
        epsilon=static.epsilon(ts.env_steps, ts.hyper),
        loss=jnp.sum(b.loss_sum, 0) / n_upd_total if with_updates else jnp.full((num_cells,), nan),
        q_mean=jnp.sum(b.q_sum, 0) / n_upd_total if with_updates else jnp.full((num_cells,), nan),
        h_norm=jnp.max(b.h_norm, 0),
    )
    return ts, metrics


# ---------------------------------------------------------------------------
# make_trainer / make_train
# ---------------------------------------------------------------------------


def make_trainer(cfg: Config, env: envs.EnvSpec | None = None) -> Trainer:
    """The run's pieces bound to its :class:`Static`; ``env`` overrides ``cfg.env``
    (probe or custom envs)."""
    static = make_static(cfg, env)
    if cfg.learner == "replay":
        warmup_block = functools.partial(replay_block, static, False)
        train_block = functools.partial(replay_block, static, True)
    else:  # pqn has no warm-up (RunShape.warmup_chunks = 0): its warmup_chunk is never run
        warmup_block = train_block = functools.partial(pqn.block, static)
    return Trainer(
        cfg=cfg,
        shape=static.shape,
        env=static.env,
        agent=static.agent,
        head_names=static.head_names,
        heads=np.asarray(static.heads),
        init=functools.partial(init_state, static),
        warmup_chunk=functools.partial(chunk, static, warmup_block, cfg.learner != "replay"),
        train_chunk=functools.partial(chunk, static, train_block, True),
        evaluate=functools.partial(evaluate, static),
    )


def split_run_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(init key, eval key) of a run: shared by ``train`` and the CLI."""
    k_init, k_eval = jax.random.split(key)
    return k_init, k_eval


class SeedBatched(NamedTuple):
    """The trainer's functions, ``jit(vmap(...))`` over a leading seed axis."""

    init: Any  # keys [N] -> TrainState [N]
    warmup_chunk: Any  # (TrainState [N], chunk index) -> (TrainState, ChunkMetrics [N])
    train_chunk: Any
    evaluate: Any  # (params [N], keys [N]) -> EvalResult [N]


def seed_batched(t: Trainer) -> SeedBatched:
    """What a notebook or a test calls chunk by chunk, on one device (the CLI and
    the benchmarks go through :mod:`lfjax.drivers.driver`, sharded over devices).

    The chunks consume (donate) the state they are given, so the replay is
    not copied per call: use the state they return, not the one passed in.
    """
    return SeedBatched(
        init=jax.jit(jax.vmap(t.init)),
        warmup_chunk=jax.jit(jax.vmap(t.warmup_chunk, in_axes=(0, None)), donate_argnums=0),
        train_chunk=jax.jit(jax.vmap(t.train_chunk, in_axes=(0, None)), donate_argnums=0),
        evaluate=jax.jit(jax.vmap(t.evaluate)),
    )


def make_train(cfg: Config, env: envs.EnvSpec | None = None):
    """``train(key) -> TrainOutput``: the whole run, pure, one scan per phase."""
    t = make_trainer(cfg, env)
    s = t.shape

    def scan_chunks(chunk_fn, ts, first, last):
        return jax.lax.scan(chunk_fn, ts, jnp.arange(first, last))

    def train(key: jax.Array, hyper: Hyper | None = None) -> TrainOutput:
        """One run; ``hyper`` (traced) overrides the config's lr, gamma and epsilon schedule."""
        k_init, k_eval = split_run_key(key)
        ts = t.init(k_init, hyper)
        if s.warmup_chunks:
            ts, m_warm = scan_chunks(t.warmup_chunk, ts, 0, s.warmup_chunks)
        ts, metrics = scan_chunks(t.train_chunk, ts, s.warmup_chunks, s.num_chunks)
        if s.warmup_chunks:
            metrics = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), m_warm, metrics)
        return TrainOutput(state=ts, metrics=metrics, eval=t.evaluate(ts.params, k_eval))

    return train
