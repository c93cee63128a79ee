"""What every learner shares: the run's carry, its static context, the vectorised
env step, a rollout of env steps, and evaluation.

A learner (the replay learner in :mod:`lfjax.learners.trainer`, ``learner=pqn`` in
:mod:`lfjax.learners.pqn`) is a *block* ``(Static, TrainState, t0) -> (TrainState,
BlockStats)`` built from these pieces: it acts through :func:`env_step` (or
:func:`rollout`), learns from the :class:`EnvStep` records, and returns the
block's sums, which :func:`lfjax.learners.trainer.chunk` turns into a metrics row.

Every function here is pure and unbatched over seeds (``vmap`` them over a
leading run axis). What is fixed before tracing (the env, the agent, the replay's
sizes, the epsilon schedule, the policy heads) comes in one :class:`Static`, built
once per config by :func:`make_static`, never traced.

Shapes: ``E`` envs, ``C`` cells (Q heads), ``A`` actions, ``D`` observation size,
``P`` evaluation heads, ``T`` steps of a rollout.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from lfjax import envs
from lfjax.agents import Agent, make_agent
from lfjax.config import DATA_AXIS, Config, RunShape, run_shape
from lfjax.hyper import Hyper
from lfjax.kernels import replay

# ---------------------------------------------------------------------------
# Carries and records
# ---------------------------------------------------------------------------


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
    q: jax.Array  # [E, C, A] every cell's Q-values of s_t in h_{t-1}: what the action was chosen on


class StepStats(NamedTuple):
    """What a vectorised step (or, summed by :func:`sum_steps`, a block of them) adds
    to the metrics row. Gains a leading ``[T]`` when stacked by a scan."""

    return_sum: jax.Array  # [] summed returns of the episodes that ended
    episodes: jax.Array  # [] int32 episodes that ended
    length_sum: jax.Array  # [] summed lengths of those episodes
    h_norm: jax.Array  # [C] largest activation norm over envs (NaN without activations)


class BlockStats(NamedTuple):
    """What one learner block returns to its chunk (sums; the chunk divides)."""

    return_sum: jax.Array  # []
    episodes: jax.Array  # [] int32
    length_sum: jax.Array  # []
    h_norm: jax.Array  # [C] max over the block's steps
    loss_sum: jax.Array  # [C] summed over the block's updates (zeros without updates)
    q_sum: jax.Array  # [C]


class EvalResult(NamedTuple):
    returns: jax.Array  # [P, N] P policy heads, N episodes each, at eval_epsilon
    lengths: jax.Array  # [P, N]
    capped: jax.Array  # [P, N] episode hit eval_max_steps before ending
    greedy_returns: jax.Array  # [N] the acting head at epsilon 0, same episodes' keys
    greedy_capped: jax.Array  # [N]


class Static(NamedTuple):
    """What the pieces need that is fixed before tracing (closed over, never traced)."""

    cfg: Config
    shape: RunShape
    env: envs.EnvSpec
    agent: Agent
    buffer: replay.Buffer  # the replay learner's sizes (its contents are in TrainState)
    epsilon: Callable[[jax.Array, Hyper], jax.Array]  # (env_steps, hyper) -> [] (linear_epsilon)
    head_names: tuple[str, ...]  # evaluation heads; the first is the acting policy
    heads: jax.Array  # [P, C] weights over cells' Q-values per head
    act_weights: jax.Array  # [C] heads[0]: the acting head
    total_updates: int  # updates of the whole run (the linear lr decay's horizon)
    # this shard's envs: num_envs / data_shards (all of them without data parallelism)
    local_envs: int


# ---------------------------------------------------------------------------
# Data shards (cfg.data_shards): one run's envs, replay and batch over devices
# ---------------------------------------------------------------------------


def sharded(static: Static) -> bool:
    return static.cfg.data_shards > 1


def local_key(static: Static, key: jax.Array) -> jax.Array:
    """A key of this shard's own: the state's key is the same on every shard (it
    advances alike), so what each shard draws (its envs' dice, its half of the batch)
    is folded with the shard's index; ``key`` itself without data shards."""
    return jax.random.fold_in(key, jax.lax.axis_index(DATA_AXIS)) if sharded(static) else key


def gather_shards(static: Static, tree):
    """Every data shard's ``tree`` (leaves of 32-bit dtypes), each leaf stacked on a
    leading ``[data_shards]`` axis (``[1]`` without shards), in one collective.

    One, not one per leaf: XLA CPU may run a computation's independent collectives at
    once, each blocking a thread of the intra-op pool until every shard has joined
    it, and they share one rendezvous id. A chunk's end had three (a psum of the
    counts, of the sums, a pmax), and CI (2026-12-17, 2 cores) aborted a 2-shard run
    on a 40 s rendezvous timeout with one shard absent: read as one shard's
    collectives holding both pool threads (not reproduced here). So the leaves
    travel bitcast (exact) in one vector, all-gathered once.
    """
    leaves, treedef = jax.tree.flatten(tree)
    if not sharded(static):
        return jax.tree.unflatten(treedef, [x[None] for x in leaves])
    bad = [x.dtype for x in leaves if x.dtype.itemsize != 4]
    if bad:
        raise TypeError(f"gather_shards packs 32-bit leaves; got {bad}")
    flat = jnp.concatenate([jax.lax.bitcast_convert_type(x, jnp.uint32).reshape(-1) for x in leaves])
    every = jax.lax.all_gather(flat, DATA_AXIS)  # [data_shards, total size]
    out, start = [], 0
    for x in leaves:
        part = every[:, start : start + x.size].reshape(every.shape[0], *x.shape)
        out.append(jax.lax.bitcast_convert_type(part, x.dtype))
        start += x.size
    return jax.tree.unflatten(treedef, out)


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


def policy_heads(num_cells: int, act_on: str, per_cell: bool) -> tuple[tuple[str, ...], np.ndarray]:
    """Weights ``[P, C]`` over cells: head 0 acts in training; then each cell
    alone and the mean of cells 1..i (the per-cell evaluation)."""
    act = np.zeros(num_cells, np.float32)
    if act_on == "mean":
        act[:] = 1.0 / num_cells
    elif act_on == "bottom":
        act[0] = 1.0
    elif act_on == "top":
        act[-1] = 1.0
    else:
        raise ValueError(f"act_on={act_on!r}: expected top, mean or bottom")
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


def broadcast(tree, n: int):
    """Every leaf ``[...]`` -> ``[n, ...]`` (one env's zero context for ``n`` envs)."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), tree)


def reset_where(done: jax.Array, tree):
    """Zero every leaf ``[E, ...]`` where ``done [E]``."""
    return jax.tree.map(lambda x: jnp.where(done.reshape(done.shape + (1,) * (x.ndim - 1)), 0, x), tree)


def lr_scale(static: Static, num_updates: jax.Array) -> jax.Array:
    """``[]``: ``lr_decay=linear``'s factor at update ``num_updates`` of the run,
    ``1 - n / total_updates`` floored at 0 (both learners; PQN's schedule)."""
    return jnp.maximum(0.0, 1.0 - num_updates.astype(jnp.float32) / static.total_updates)


def make_static(cfg: Config, env: envs.EnvSpec | None = None) -> Static:
    """The run's :class:`Static`; ``env`` overrides ``cfg.env`` (probe or custom envs)."""
    shape = run_shape(cfg)
    if env is None:
        env = envs.make_env(cfg.env, cfg.sticky_prob, cfg.max_episode_steps)
    agent = make_agent(cfg, env)
    head_names, heads = policy_heads(agent.num_cells, cfg.act_on, cfg.eval_per_cell)
    trained = shape.num_chunks - shape.warmup_chunks
    local_envs = cfg.num_envs // cfg.data_shards
    return Static(
        cfg=cfg,
        shape=shape,
        env=env,
        agent=agent,
        # a shard's part: 1/data_shards of the envs, the transitions and each batch
        buffer=replay.make_buffer(
            cfg.buffer_size // cfg.data_shards, local_envs, cfg.batch_size // cfg.data_shards, agent.seq_len
        ),
        # the replay warm-up acts at eps_start: the anneal starts with the first update
        epsilon=linear_epsilon(shape.total_steps, shape.warmup_chunks * shape.chunk_steps),
        head_names=head_names,
        heads=jnp.asarray(heads),
        act_weights=jnp.asarray(heads[0]),
        total_updates=trained * shape.blocks_per_chunk * shape.updates_per_block,
        local_envs=local_envs,
    )


# ---------------------------------------------------------------------------
# Acting
# ---------------------------------------------------------------------------


def q_batch(agent: Agent, params, context, obs: jax.Array):
    """Every cell's Q-values of ``E`` envs: ``(q [E, C, A], context' [E, ...])``
    (``agent.act`` vmapped over envs, the parameters shared)."""
    return jax.vmap(agent.act, in_axes=(None, 0, 0))(params, context, obs)


def head_actions(q: jax.Array, weights: jax.Array, epsilon: jax.Array, key: jax.Array):
    """Epsilon-greedy actions of ``E`` envs on the head ``weights [C]`` of every cell's
    ``q [E, C, A]``: ``(action [E], q_head [E, A])``; one key per env from ``key``."""
    chex.assert_rank(q, 3)
    chex.assert_shape(weights, (q.shape[1],))
    q_head = jnp.einsum("eca,c->ea", q, weights)
    keys = jax.random.split(key, q.shape[0])
    action = jax.vmap(epsilon_greedy, in_axes=(0, 0, None))(keys, q_head, epsilon)
    return action, q_head


def act_on_head(agent: Agent, params, context, obs: jax.Array, weights: jax.Array, epsilon: jax.Array, key: jax.Array):
    """Epsilon-greedy actions of ``E`` envs on the head ``weights [C]``, and that head's
    Q-values: ``(action [E], q_head [E, A], context' [E, ...])``; one key per env from ``key``."""
    q, context_new = q_batch(agent, params, context, obs)
    action, q_head = head_actions(q, weights, epsilon, key)
    return action, q_head, context_new


def act(static: Static, params, context, obs: jax.Array, weights: jax.Array, epsilon: jax.Array, key: jax.Array):
    """:func:`act_on_head` without the Q-values: ``(action [E], context' [E, ...])``."""
    action, _, context_new = act_on_head(static.agent, params, context, obs, weights, epsilon, key)
    return action, context_new


def env_step(static: Static, ts: TrainState) -> tuple[TrainState, EnvStep, StepStats]:
    """One step of every env, epsilon-greedy on the acting head at the schedule's
    epsilon: ``(state after, EnvStep [E, ...], StepStats)``.

    Advances ``env_steps`` by ``E`` (all shards' envs: the count is the run's);
    where an episode ended (terminated or truncated) the env has reset, its
    context h is zeroed, ``is_first`` is set and its return and length restart
    from 0. ``EnvStep.next_context`` keeps h_t from before that reset: the
    context the final observation is seen in.
    """
    chex.assert_shape([ts.is_first, ts.ep_return, ts.ep_length], (static.local_envs,))
    chex.assert_rank(ts.obs, 2)
    key, k_act, k_env = jax.random.split(ts.key, 3)
    k_act, k_env = local_key(static, k_act), local_key(static, k_env)
    eps = static.epsilon(ts.env_steps, ts.hyper)
    q, ctx_new = q_batch(static.agent, ts.params, ts.context, ts.obs)
    action, _ = head_actions(q, static.act_weights, eps, k_act)
    obs, env_state, reward, terminated, truncated, final_obs = envs.step(static.env, k_env, ts.env_state, action)
    done = terminated | truncated
    step = EnvStep(
        obs=ts.obs,
        context=ts.context,
        is_first=ts.is_first,
        action=action.astype(jnp.int32),
        # what the learner sees; returns and metrics stay in the env's own units
        reward=reward if static.cfg.reward_scale == 1.0 else reward * static.cfg.reward_scale,
        terminated=terminated,
        truncated=truncated,
        next_obs=final_obs,
        next_context=ctx_new,
        q=q,
    )
    ep_return = ts.ep_return + reward
    ep_length = ts.ep_length + 1
    stats = StepStats(
        return_sum=jnp.sum(jnp.where(done, ep_return, 0.0)),
        episodes=jnp.sum(done).astype(jnp.int32),
        length_sum=jnp.sum(jnp.where(done, ep_length, 0)),
        h_norm=activation_norm(ctx_new, static.agent.num_cells),
    )
    ts = ts._replace(
        env_state=env_state,
        obs=obs,
        context=reset_where(done, ctx_new),
        is_first=done,
        ep_return=jnp.where(done, 0.0, ep_return),
        ep_length=jnp.where(done, 0, ep_length),
        env_steps=ts.env_steps + static.cfg.num_envs,
        key=key,
    )
    return ts, step, stats


def rollout(static: Static, ts: TrainState, num_steps: int) -> tuple[TrainState, EnvStep, StepStats]:
    """``num_steps`` (T) env steps in a scan: ``(state after, EnvStep [T, E, ...],
    StepStats [T, ...])``, what an on-policy learner learns from."""

    def one(ts, _):
        ts, step, stats = env_step(static, ts)
        return ts, (step, stats)

    ts, (steps, stats) = jax.lax.scan(one, ts, None, length=num_steps)
    return ts, steps, stats


def sum_steps(stats: StepStats) -> StepStats:
    """``StepStats [T, ...]`` -> one block's: sums over T, the max activation norm."""
    return StepStats(
        return_sum=jnp.sum(stats.return_sum),
        episodes=jnp.sum(stats.episodes),
        length_sum=jnp.sum(stats.length_sum),
        h_norm=jnp.max(stats.h_norm, 0),
    )


# ---------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------


class EvalCarry(NamedTuple):
    """One head's evaluation loop, leaves ``[N, ...]`` over its N episodes."""

    env_state: Any
    obs: jax.Array  # [N, D]
    context: Any  # [N, ...]
    ret: jax.Array  # [N] return so far (frozen once the episode ended)
    length: jax.Array  # [N] int32
    done: jax.Array  # [N] the episode has ended
    key: jax.Array


def _stepped(c, env_state, obs, context, r, ended):
    """An evaluation carry (:class:`EvalCarry`, :class:`EvalPool`) after its envs' step:
    an ended episode's env runs on (auto-reset), its return and length frozen."""
    live = jnp.logical_not(c.done)
    return c._replace(
        env_state=env_state,
        obs=obs,
        context=reset_where(ended, context),
        ret=c.ret + jnp.where(live, r, 0.0),
        length=c.length + live.astype(jnp.int32),
        done=c.done | ended,
    )


def eval_head(static: Static, params, weights: jax.Array, epsilon: jax.Array, key: jax.Array, n_eval=None):
    """``n_eval`` (N; default ``eval_episodes``) episodes, one per env, epsilon-greedy on
    the head ``weights [C]``, until all ended or one reached ``eval_max_steps``:
    ``(returns [N], lengths [N], capped [N])``, capped where it had not ended."""
    cfg = static.cfg
    n_eval = cfg.eval_episodes if n_eval is None else n_eval
    chex.assert_shape(weights, (static.agent.num_cells,))
    k_reset, k_loop = jax.random.split(key)
    obs, env_state = envs.reset(static.env, k_reset, n_eval)
    zeros = jnp.zeros((n_eval,), jnp.float32)
    init = EvalCarry(
        env_state=env_state,
        obs=obs,
        context=broadcast(static.agent.init_context(), n_eval),
        ret=zeros,
        length=jnp.zeros((n_eval,), jnp.int32),
        done=jnp.zeros((n_eval,), bool),
        key=k_loop,
    )

    def cond(c: EvalCarry):
        return jnp.logical_not(jnp.all(c.done)) & (jnp.max(c.length) < cfg.eval_max_steps)

    def body(c: EvalCarry):
        key, k_act, k_env = jax.random.split(c.key, 3)
        a, ctx_new = act(static, params, c.context, c.obs, weights, epsilon, k_act)
        obs, env_state, r, term, trunc, _ = envs.step(static.env, k_env, c.env_state, a)
        return _stepped(c, env_state, obs, ctx_new, r, term | trunc)._replace(key=key)

    c = jax.lax.while_loop(cond, body, init)
    return c.ret, c.length, jnp.logical_not(c.done)


# Smallest stage of an evaluation's pool (:func:`play_episodes`). Each stage is one
# more loop to compile (~6 s each for AD on Seaquest here), and below ~32 slots a
# stage saves little: on a Seaquest AD policy (448 episodes, 1 seed) the pool evaluated
# in 10.9 s with stages halving down to 28 slots (5 loops, compile ~30 s), 11.3 s
# down to 7 (7 loops, ~47 s), 14.6 s quartering down to 7 (4 loops, ~24 s), 33.3 s
# unstaged (1 loop, ~7 s)
# (benchmarks/NOTES.md, 40th session; benchmarks/results/2026-12-24-vm-eval-pool-*.json).
SMALLEST_EVAL_STAGE = 32


def eval_stages(num_episodes: int, smallest: int = SMALLEST_EVAL_STAGE) -> tuple[int, ...]:
    """The slots of each stage of :func:`play_episodes`: ``num_episodes``, then halved
    (rounded up) while above ``smallest``."""
    sizes = [num_episodes]
    while sizes[-1] > smallest:
        sizes.append(-(-sizes[-1] // 2))
    return tuple(sizes)


class EvalPool(NamedTuple):
    """The episodes an evaluation stage plays, leaves ``[B, ...]`` over its B slots."""

    episode: jax.Array  # [B] int32: which of the M episodes each slot plays
    weights: jax.Array  # [B, C] that episode's head
    epsilon: jax.Array  # [B]
    key: jax.Array  # [B] that episode's own dice
    env_state: Any
    obs: jax.Array  # [B, D]
    context: Any  # [B, ...]
    ret: jax.Array  # [B] return so far (frozen once the episode ended)
    length: jax.Array  # [B] int32
    done: jax.Array  # [B]


def play_episodes(static: Static, params, weights: jax.Array, epsilon: jax.Array, keys: jax.Array, stages=None):
    """``M`` episodes, episode ``m`` epsilon-greedy at ``epsilon [M]`` on the head
    ``weights [M, C]`` with the dice of ``keys [M]``, until all ended or one reached
    ``eval_max_steps``: ``(returns [M], lengths [M], capped [M])``, capped where it
    had not ended.

    All start at once, and an ended episode's slot steps on (frozen) until the pool
    is compacted: when no more than the next stage's slots (``stages``, default
    :func:`eval_stages`) are still playing, those move to a loop of that many slots.
    Playing all M to the end of the longest had ~4x the steps the episodes needed
    (AD on Seaquest, 2026-12-24: mean length ~460, the longest of 448 ~1,900). Each
    episode draws from its own key, so what it plays does not depend on the stages
    or its slot (tested: compacted equals uncompacted, equals each episode alone).
    Gymnax envs only: a host env's state cannot be reordered (:func:`eval_head`).
    """
    m = weights.shape[0]
    chex.assert_shape(weights, (m, static.agent.num_cells))
    chex.assert_shape(epsilon, (m,))
    chex.assert_shape(keys, (m,))
    stages = eval_stages(m) if stages is None else tuple(stages)
    if stages[0] != m or any(b > a for a, b in zip(stages, stages[1:], strict=False)):
        raise ValueError(f"stages={stages}: must start at the {m} episodes and not grow")
    cap = static.cfg.eval_max_steps
    k_reset = jax.vmap(jax.random.split)(keys)
    obs, env_state = envs.reset(static.env, k_reset[:, 0], m)
    pool = EvalPool(
        episode=jnp.arange(m, dtype=jnp.int32),
        weights=weights,
        epsilon=epsilon,
        key=k_reset[:, 1],
        env_state=env_state,
        obs=obs,
        context=broadcast(static.agent.init_context(), m),
        ret=jnp.zeros((m,), jnp.float32),
        length=jnp.zeros((m,), jnp.int32),
        done=jnp.zeros((m,), bool),
    )

    def body(p: EvalPool):
        k = jax.vmap(lambda key: jax.random.split(key, 3))(p.key)
        q, ctx_new = q_batch(static.agent, params, p.context, p.obs)
        q_head = jnp.einsum("bca,bc->ba", q, p.weights)
        a = jax.vmap(epsilon_greedy)(k[:, 1], q_head, p.epsilon)
        obs, env_state, r, term, trunc, _ = envs.step(static.env, k[:, 2], p.env_state, a)
        return _stepped(p, env_state, obs, ctx_new, r, term | trunc)._replace(key=k[:, 0])

    ret = jnp.zeros((m,), jnp.float32)
    length = jnp.zeros((m,), jnp.int32)
    done = jnp.zeros((m,), bool)
    for i in range(len(stages)):
        after = stages[i + 1] if i + 1 < len(stages) else 0

        def cond(p: EvalPool, after=after):
            # every playing episode has played every step: all their lengths are the max
            return (jnp.sum(jnp.logical_not(p.done)) > after) & (jnp.max(p.length) < cap)

        pool = jax.lax.while_loop(cond, body, pool)
        # every slot's episode as it stands (a later stage overwrites those still playing)
        ret, length, done = (
            x.at[pool.episode].set(v)
            for x, v in zip((ret, length, done), (pool.ret, pool.length, pool.done), strict=True)
        )
        if after:
            # the playing first (stable: False sorts first); the cap stops every stage
            # at once, so none still playing is dropped unless its values are written
            keep = jnp.argsort(pool.done, stable=True)[:after]
            pool = jax.tree.map(lambda x, keep=keep: x[keep], pool)
    return ret, length, jnp.logical_not(done)


def evaluate(static: Static, params, key: jax.Array) -> EvalResult:
    """``eval_episodes`` episodes per head at ``eval_epsilon`` (the reference's
    evaluate_policy), and the acting head greedy; same protocol as training."""
    heads = static.heads
    num_heads = heads.shape[0]
    # One key for every head (common random numbers): heads that are the same
    # policy (the acting head and the top cell, under act_on=top) get the same
    # episodes, and differences between heads are the policies', not the dice's.
    ws = jnp.concatenate([heads, heads[:1]])
    eps = jnp.concatenate([jnp.full((num_heads,), static.cfg.eval_epsilon, jnp.float32), jnp.zeros((1,), jnp.float32)])

    # Data shards: each plays its part of the episodes (ceil(N / shards), its own dice),
    # and one all-gather joins them; every shard playing all N was the same work twice.
    n_eval = static.cfg.eval_episodes
    n_local = -(-n_eval // static.cfg.data_shards)
    key = local_key(static, key)

    if envs.on_host(static.env):

        def one_head(w, e, k):
            return eval_head(static, params, w, e, k, n_local)

        ret, length, capped = jax.vmap(one_head, in_axes=(0, 0, None))(ws, eps, key)
    else:
        # every head's episodes in one pool, head-major; episode n of every head has the same key
        n = jnp.arange((num_heads + 1) * n_local) % n_local
        keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, n)
        played = play_episodes(static, params, jnp.repeat(ws, n_local, axis=0), jnp.repeat(eps, n_local), keys)
        ret, length, capped = (x.reshape(num_heads + 1, n_local) for x in played)
    if sharded(static):
        every = gather_shards(static, (ret, length, capped.astype(jnp.int32)))  # [shards, heads + 1, n_local]
        ret, length, capped = (jnp.moveaxis(x, 0, 1).reshape(x.shape[1], -1)[:, :n_eval] for x in every)
        capped = capped.astype(bool)
    return EvalResult(
        returns=ret[:-1], lengths=length[:-1], capped=capped[:-1], greedy_returns=ret[-1], greedy_capped=capped[-1]
    )
