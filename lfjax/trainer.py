"""The training harness: ``make_train(config) -> train(key)``.

Structure of a run (all static, decided from the config before tracing)::

    run   = warm-up chunks (acting only, filling the replay) + train chunks
    chunk = blocks_per_chunk blocks      -> one metrics row
    block = acts_per_block vectorised env steps, then updates_per_block updates

With ``learner=pqn`` (:mod:`lfjax.pqn`) a block is one rollout of
``rollout_steps`` vectorised steps and its epochs of minibatch updates, with
no replay, no target network and no warm-up; the env step, the chunk, its
metrics, the evaluation and the CLI's driver are the same.

The update schedule is part of the loop structure rather than a traced
``lax.cond``: under ``vmap`` over seeds a ``cond`` would run both branches.

``train(key)`` runs the whole thing as one ``lax.scan`` per phase, pure, so
``jax.jit(jax.vmap(train))(keys)`` is a seed sweep. :mod:`lfjax.driver` drives
the same chunk functions one chunk per call (for the CLI and the benchmarks),
which gives progress, metrics written as they come and checkpoints, with the
same result as ``train`` for the same key.

``lfjax.train`` re-exports this module and is the ``python -m lfjax.train``
entry; the trainer itself imports nothing of the CLI.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from lfjax import envs, pqn, replay
from lfjax.agents import Agent, make_agent
from lfjax.config import Config, RunShape, run_shape
from lfjax.hyper import Hyper, from_config


class TrainState(NamedTuple):
    """Everything one seed's run carries (a ``[N, ...]`` batch when vmapped)."""

    params: Any
    target_params: Any
    opt_state: Any
    buffer_state: Any
    env_state: Any
    obs: jax.Array  # [E, D] s_t of every env
    context: Any  # [E, ...] h_{t-1} of every env (the agent's context pytree)
    is_first: jax.Array  # [E] s_t starts an episode
    ep_return: jax.Array  # [E] return so far of the running episodes
    ep_length: jax.Array  # [E]
    env_steps: jax.Array  # [] int32, summed over envs
    num_updates: jax.Array  # [] int32
    key: jax.Array
    hyper: Hyper  # the run's traced settings (one grid point of a sweep)


class EnvStep(NamedTuple):
    """One vectorised env step, leaves ``[E, ...]``: what both learners learn from."""

    obs: jax.Array  # s_t
    context: Any  # h_{t-1} the action was taken in
    is_first: jax.Array  # s_t starts an episode
    action: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    next_obs: jax.Array  # s_{t+1}: the final observation where the episode ended
    next_context: Any  # h_t, before the reset at an episode end: the context s_{t+1} is seen in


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


class EvalResult(NamedTuple):
    returns: jax.Array  # [P, N] P policy heads, N episodes each, at eval_epsilon
    lengths: jax.Array  # [P, N]
    capped: jax.Array  # [P, N] episode hit eval_max_steps before ending
    greedy_returns: jax.Array  # [N] the acting head at epsilon 0, same episodes' keys
    greedy_capped: jax.Array  # [N]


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
# Small kernels
# ---------------------------------------------------------------------------


def epsilon_greedy(key: jax.Array, q: jax.Array, epsilon: jax.Array) -> jax.Array:
    """One action from ``q [A]``: uniform with probability ``epsilon``, else greedy."""
    chex.assert_rank(q, 1)
    k_explore, k_action = jax.random.split(key)
    explore = jax.random.uniform(k_explore) < epsilon
    return jnp.where(explore, jax.random.randint(k_action, (), 0, q.shape[0]), jnp.argmax(q))


def linear_epsilon(total_steps: int, anneal_start: int):
    """``schedule(env_steps, hyper)``: eps_start to eps_end over ``eps_fraction x
    total_steps`` env steps that begin at ``anneal_start`` (the first update).

    The AD reference's semantics (``linear_schedule(..., max(step - learning_starts,
    0))``): the replay warm-up acts at eps_start, so the anneal is not spent
    before anything has been learnt.
    """

    def schedule(env_steps, hyper: Hyper):
        decay = hyper.eps_fraction * total_steps
        since = jnp.maximum(env_steps - anneal_start, 0).astype(jnp.float32)
        frac = jnp.minimum(1.0, since / jnp.maximum(decay, 1e-9))
        eps = hyper.eps_start + frac * (hyper.eps_end - hyper.eps_start)
        return jnp.where(decay > 0, eps, jnp.where(env_steps >= anneal_start, hyper.eps_end, hyper.eps_start))

    return schedule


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


def policy_heads(num_cells: int, act_on: str, per_cell: bool) -> tuple[tuple[str, ...], np.ndarray]:
    """Weights ``[P, C]`` over cells: head 0 acts in training; then each cell
    alone and the mean of cells 1..i (the per-cell evaluation)."""
    act = np.zeros(num_cells, np.float32)
    if act_on == "mean":
        act[:] = 1.0 / num_cells
    else:
        act[-1] = 1.0
    names, rows = ["act"], [act]
    if per_cell and num_cells > 1:
        for i in range(num_cells):
            names.append(f"cell{i}")
            rows.append(np.eye(num_cells, dtype=np.float32)[i])
        for i in range(2, num_cells + 1):
            w = np.zeros(num_cells, np.float32)
            w[:i] = 1.0 / i
            names.append(f"mean0-{i - 1}")
            rows.append(w)
    return tuple(names), np.stack(rows)


def activation_norm(ctx, num_cells: int) -> jax.Array:
    """``[C]``: the largest L2 norm over envs of each cell's activations in ``ctx``
    (a context with ``h [E, C, W]``); NaN for an agent that carries none."""
    h = getattr(ctx, "h", None)
    if h is None:
        return jnp.full((num_cells,), jnp.nan, jnp.float32)
    chex.assert_rank(h, 3)
    return jnp.max(jnp.sqrt(jnp.sum(jnp.square(h.astype(jnp.float32)), -1)), 0)


def _broadcast(tree, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), tree)


def _reset_where(done: jax.Array, tree):
    """Zero every leaf ``[E, ...]`` where ``done [E]``."""
    return jax.tree.map(lambda x: jnp.where(done.reshape(done.shape + (1,) * (x.ndim - 1)), 0, x), tree)


# ---------------------------------------------------------------------------
# make_trainer / make_train
# ---------------------------------------------------------------------------


def make_trainer(cfg: Config, env: envs.EnvSpec | None = None) -> Trainer:
    """The run's pieces; ``env`` overrides ``cfg.env`` (probe or custom envs)."""
    shape = run_shape(cfg)
    if env is None:
        env = envs.make_env(cfg.env, cfg.sticky_prob, cfg.max_episode_steps)
    agent = make_agent(cfg, env)
    n_env = cfg.num_envs
    use_replay = cfg.learner == "replay"
    buffer = replay.make_buffer(cfg.buffer_size, n_env, cfg.batch_size, agent.seq_len)
    epsilon = linear_epsilon(shape.total_steps, shape.warmup_chunks * shape.chunk_steps)
    head_names, heads = policy_heads(agent.num_cells, cfg.act_on, cfg.eval_per_cell)
    act_w = jnp.asarray(heads[0])
    stored = agent.context_shape is not None
    act_batch = jax.vmap(agent.act, in_axes=(None, 0, 0))

    def init(key: jax.Array, hyper: Hyper | None = None) -> TrainState:
        k_param, k_env, k_run = jax.random.split(key, 3)
        params = agent.init(k_param)
        obs, env_state = envs.reset(env, k_env, n_env)
        item = replay.example_item(env.obs_dim, env.obs_dtype, agent.context_shape)
        return TrainState(
            params=params,
            target_params=params if use_replay else (),  # pqn: no target network
            opt_state=agent.init_opt(params),
            buffer_state=buffer.init(item) if use_replay else (),  # pqn: no replay
            env_state=env_state,
            obs=obs,
            context=_broadcast(agent.init_context(), n_env),
            is_first=jnp.ones((n_env,), bool),
            ep_return=jnp.zeros((n_env,), jnp.float32),
            ep_length=jnp.zeros((n_env,), jnp.int32),
            env_steps=jnp.int32(0),
            num_updates=jnp.int32(0),
            key=k_run,
            hyper=from_config(cfg) if hyper is None else jax.tree.map(jnp.float32, hyper),
        )

    # ---- one vectorised env step (both learners) ----------------------------
    def env_step(ts: TrainState):
        """epsilon-greedy on the acting head, one step of every env: (state, EnvStep, stats)."""
        key, k_act, k_env = jax.random.split(ts.key, 3)
        eps = epsilon(ts.env_steps, ts.hyper)
        q, ctx_new = act_batch(ts.params, ts.context, ts.obs)  # [E, C, A]
        q_act = jnp.einsum("eca,c->ea", q, act_w)
        action = jax.vmap(epsilon_greedy, in_axes=(0, 0, None))(jax.random.split(k_act, n_env), q_act, eps)
        obs, env_state, reward, terminated, truncated, final_obs = envs.step(env, k_env, ts.env_state, action)
        done = terminated | truncated
        step = EnvStep(
            obs=ts.obs,
            context=ts.context,
            is_first=ts.is_first,
            action=action.astype(jnp.int32),
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            next_obs=final_obs,
            next_context=ctx_new,
        )
        ep_return = ts.ep_return + reward
        ep_length = ts.ep_length + 1
        stats = (
            jnp.sum(jnp.where(done, ep_return, 0.0)),
            jnp.sum(done).astype(jnp.int32),
            jnp.sum(jnp.where(done, ep_length, 0)),
            activation_norm(ctx_new, agent.num_cells),
        )
        ts = ts._replace(
            env_state=env_state,
            obs=obs,
            context=_reset_where(done, ctx_new),
            is_first=done,
            ep_return=jnp.where(done, 0.0, ep_return),
            ep_length=jnp.where(done, 0, ep_length),
            env_steps=ts.env_steps + n_env,
            key=key,
        )
        return ts, step, stats

    def act_step(ts: TrainState, t):
        # t: unbatched index of this vectorised step in the run (replay slot).
        buffer_state = ts.buffer_state
        ts, s, stats = env_step(ts)
        tr = replay.Transition(
            obs=s.obs.astype(env.obs_dtype),
            action=s.action,
            reward=s.reward,
            terminated=s.terminated,
            next_obs=s.next_obs.astype(env.obs_dtype),
            is_first=s.is_first,
            context=s.context.h.astype(replay.CONTEXT_DTYPE) if stored else None,
        )
        return ts._replace(buffer_state=buffer.add(buffer_state, tr, t)), stats

    # lr_decay=linear (both learners; PQN's): lr at update n is lr * (1 - n / updates of the run)
    total_updates = (shape.num_chunks - shape.warmup_chunks) * shape.blocks_per_chunk * shape.updates_per_block

    def lr_scale(n):
        return jnp.maximum(0.0, 1.0 - n.astype(jnp.float32) / total_updates)

    def update_step(ts: TrainState, t_written):
        key, k_sample = jax.random.split(ts.key)
        batch = buffer.sample(ts.buffer_state, k_sample, t_written)
        hyper = ts.hyper
        if cfg.lr_decay == "linear":
            hyper = hyper._replace(lr=hyper.lr * lr_scale(ts.num_updates))
        params, opt_state, m = agent.update(ts.params, ts.target_params, ts.opt_state, batch, hyper)
        ts = ts._replace(params=params, opt_state=opt_state, num_updates=ts.num_updates + 1, key=key)
        return ts, m

    def replay_block(with_updates: bool):
        def block(ts: TrainState, t0):
            steps_before = ts.env_steps
            ts_acts = t0 + jnp.arange(shape.acts_per_block)
            ts, (ret, eps_done, lens, h_norm) = jax.lax.scan(act_step, ts, ts_acts)
            stats = (jnp.sum(ret), jnp.sum(eps_done), jnp.sum(lens), jnp.max(h_norm, 0))
            c = agent.num_cells
            if with_updates:
                written = jnp.full((shape.updates_per_block,), t0 + shape.acts_per_block)
                ts, m = jax.lax.scan(update_step, ts, written)
                losses, qs = jnp.sum(m.loss, 0), jnp.sum(m.q_mean, 0)
                sync = (ts.env_steps // cfg.target_update_every) > (steps_before // cfg.target_update_every)
                target = jax.tree.map(lambda p, t: jnp.where(sync, p, t), ts.params, ts.target_params)
                ts = ts._replace(target_params=target)
            else:
                losses = qs = jnp.zeros((c,), jnp.float32)
            return ts, (*stats, losses, qs)

        return block

    # ---- learner=pqn: one rollout, its Q(lambda) targets, its epochs (lfjax.pqn) ----
    q_rollout = jax.vmap(act_batch, in_axes=(None, 0, 0))  # [T, E] states

    def pqn_block(ts: TrainState, t0):
        def one(ts, _):
            ts, s, stats = env_step(ts)
            return ts, (s, stats)

        ts, (ro, (ret, eps_done, lens, h_norm)) = jax.lax.scan(one, ts, None, length=shape.acts_per_block)
        q_next, _ = q_rollout(ts.params, ro.next_context, ro.next_obs)  # [T, E, C, A], rollout params
        y = pqn.cell_lambda_targets(ro.reward, ro.terminated, ro.truncated, q_next, ts.hyper.gamma, cfg.td_lambda)
        samples = pqn.flatten(pqn.Samples(obs=ro.obs, context=ro.context, action=ro.action, y=y))
        key, k_epochs = jax.random.split(ts.key)
        n0 = ts.num_updates
        params, opt_state, m = pqn.epochs(
            agent.fit,
            ts.params,
            ts.opt_state,
            samples,
            k_epochs,
            cfg.num_epochs,
            cfg.num_minibatches,
            ts.hyper,
            (lambda i: lr_scale(n0 + i)) if cfg.lr_decay == "linear" else (lambda i: jnp.float32(1.0)),
        )
        ts = ts._replace(params=params, opt_state=opt_state, num_updates=n0 + shape.updates_per_block, key=key)
        stats = (jnp.sum(ret), jnp.sum(eps_done), jnp.sum(lens), jnp.max(h_norm, 0))
        return ts, (*stats, jnp.sum(m.loss, (0, 1)), jnp.sum(m.q_mean, (0, 1)))

    def make_chunk(block, with_updates: bool):
        def chunk(ts: TrainState, index: jax.Array):
            """Chunk number ``index`` of the run (an unbatched int: vmap with in_axes None)."""
            t0 = index * shape.blocks_per_chunk * shape.acts_per_block
            block_t0 = t0 + shape.acts_per_block * jnp.arange(shape.blocks_per_chunk)
            ts, (ret, n_ep, lens, h_norm, losses, qs) = jax.lax.scan(block, ts, block_t0)
            n_ep_total = jnp.sum(n_ep)
            n_upd_total = shape.blocks_per_chunk * shape.updates_per_block
            nan = jnp.float32(jnp.nan)
            safe = jnp.maximum(n_ep_total, 1)
            metrics = ChunkMetrics(
                env_steps=ts.env_steps,
                episodes=n_ep_total,
                return_mean=jnp.where(n_ep_total > 0, jnp.sum(ret) / safe, nan),
                length_mean=jnp.where(n_ep_total > 0, jnp.sum(lens) / safe, nan),
                epsilon=epsilon(ts.env_steps, ts.hyper),
                loss=jnp.sum(losses, 0) / n_upd_total if with_updates else jnp.full((agent.num_cells,), nan),
                q_mean=jnp.sum(qs, 0) / n_upd_total if with_updates else jnp.full((agent.num_cells,), nan),
                h_norm=jnp.max(h_norm, 0),
            )
            return ts, metrics

        return chunk

    eval_heads = jnp.asarray(heads)
    n_eval = cfg.eval_episodes

    def evaluate(params, key: jax.Array) -> EvalResult:
        """``eval_episodes`` episodes per head at ``eval_epsilon`` (the reference's
        evaluate_policy), and the acting head greedy; same protocol as training."""

        def run_head(w, eps, key):
            k_reset, k_loop = jax.random.split(key)
            obs, env_state = envs.reset(env, k_reset, n_eval)
            zeros = jnp.zeros((n_eval,), jnp.float32)
            init = (
                env_state,
                obs,
                _broadcast(agent.init_context(), n_eval),
                zeros,
                jnp.zeros((n_eval,), jnp.int32),
                jnp.zeros((n_eval,), bool),
                k_loop,
            )

            def cond(c):
                return jnp.logical_not(jnp.all(c[5])) & (jnp.max(c[4]) < cfg.eval_max_steps)

            def body(c):
                env_state, obs, ctx, ret, length, done, key = c
                key, k_act, k_env = jax.random.split(key, 3)
                q, ctx_new = act_batch(params, ctx, obs)
                a = jax.vmap(epsilon_greedy, in_axes=(0, 0, None))(
                    jax.random.split(k_act, n_eval), jnp.einsum("eca,c->ea", q, w), eps
                )
                obs, env_state, r, term, trunc, _ = envs.step(env, k_env, env_state, a)
                live = jnp.logical_not(done)
                ended = term | trunc
                return (
                    env_state,
                    obs,
                    _reset_where(ended, ctx_new),
                    ret + jnp.where(live, r, 0.0),
                    length + live.astype(jnp.int32),
                    done | ended,
                    key,
                )

            c = jax.lax.while_loop(cond, body, init)
            return c[3], c[4], jnp.logical_not(c[5])

        # One key for every head (common random numbers): heads that are the same
        # policy (the acting head and the top cell, under act_on=top) get the same
        # episodes, and differences between heads are the policies', not the dice's.
        ws = jnp.concatenate([eval_heads, eval_heads[:1]])
        eps = jnp.concatenate([jnp.full((len(heads),), cfg.eval_epsilon, jnp.float32), jnp.zeros((1,), jnp.float32)])
        ret, length, capped = jax.vmap(run_head, in_axes=(0, 0, None))(ws, eps, key)
        return EvalResult(
            returns=ret[:-1], lengths=length[:-1], capped=capped[:-1], greedy_returns=ret[-1], greedy_capped=capped[-1]
        )

    return Trainer(
        cfg=cfg,
        shape=shape,
        env=env,
        agent=agent,
        head_names=head_names,
        heads=heads,
        init=init,
        # pqn has no warm-up (RunShape.warmup_chunks = 0): its warmup_chunk is never run
        warmup_chunk=make_chunk(replay_block(False), False) if use_replay else make_chunk(pqn_block, True),
        train_chunk=make_chunk(replay_block(True), True) if use_replay else make_chunk(pqn_block, True),
        evaluate=evaluate,
    )


def split_run_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(init key, eval key) of a run: shared by ``train`` and the CLI."""
    k_init, k_eval = jax.random.split(key)
    return k_init, k_eval


def seed_keys(seed: int, num_seeds: int) -> jax.Array:
    """Seed i of a sweep gets the same key whatever ``num_seeds`` is."""
    base = jax.random.key(seed)
    return jnp.stack([jax.random.fold_in(base, i) for i in range(num_seeds)])


class SeedBatched(NamedTuple):
    """The trainer's functions, ``jit(vmap(...))`` over a leading seed axis."""

    init: Any  # keys [N] -> TrainState [N]
    warmup_chunk: Any  # (TrainState [N], chunk index) -> (TrainState, ChunkMetrics [N])
    train_chunk: Any
    evaluate: Any  # (params [N], keys [N]) -> EvalResult [N]


def seed_batched(t: Trainer) -> SeedBatched:
    """What a notebook or a test calls chunk by chunk, on one device (the CLI and
    the benchmarks go through :mod:`lfjax.driver`, sharded over devices).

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
