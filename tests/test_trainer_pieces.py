"""The trainer's pieces on their own (lfjax.learners.rollout, lfjax.learners.trainer, lfjax.learners.pqn.block):
the env step, the replay learner's acting and update blocks, a chunk's metrics,
pqn's block on the shared rollout, and evaluation's common random numbers.

Tiny configs, one compilation per piece.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax.learners import pqn, rollout, trainer
from lfjax.learners.rollout import BlockStats
from tests.helpers import tiny_cfg

# train_every=8 over 4 envs: 2 vectorised steps per block, 1 update; the stored context
# (the classic preset's is burn-in, whose 10-step windows two written steps do not fill)
CFG = dict(train_every=8, target_update_every=1000, context="stored")


@functools.cache
def static(**kw):
    return rollout.make_static(tiny_cfg(**dict(CFG, **kw)))


_JITTED = {}


def jitted(fn, st):
    """``jit(fn(st, ...))``, one per piece and Static: tests that share one compile once."""
    key = (fn, id(st))  # a Static is not hashable; static() returns the same one per config
    if key not in _JITTED:
        _JITTED[key] = jax.jit(functools.partial(fn, st))
    return _JITTED[key]


def fresh(st, seed=0):
    return jitted(trainer.init_state, st)(jax.random.key(seed))


def leaves_where(mask, tree):
    """Every leaf ``[E, ...]`` of ``tree`` at the envs where ``mask [E]``."""
    return [np.asarray(x)[np.asarray(mask)] for x in jax.tree.leaves(tree)]


def test_env_step_advances_and_resets_where_episodes_end():
    st = static()
    n_env = st.cfg.num_envs
    step_fn = jitted(rollout.env_step, st)
    ts = fresh(st)
    mixed = 0  # steps where some envs ended and some did not
    for _ in range(200):
        ts1, s, stats = step_fn(ts)
        done = np.asarray(s.terminated | s.truncated)
        assert int(ts1.env_steps) == int(ts.env_steps) + n_env
        # the record is of s_t as it was acted on
        np.testing.assert_array_equal(s.obs, ts.obs)
        np.testing.assert_array_equal(s.is_first, ts.is_first)
        for a, b in zip(jax.tree.leaves(s.context), jax.tree.leaves(ts.context), strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ts1.is_first, done)
        # where an episode ended: the context is zeroed, return and length restart
        for x in leaves_where(done, ts1.context):
            assert not x.any()
        assert not np.asarray(ts1.ep_return)[done].any() and not np.asarray(ts1.ep_length)[done].any()
        # elsewhere the episode runs on in the context h_t the step produced
        live = ~done
        for a, b in zip(leaves_where(live, ts1.context), leaves_where(live, s.next_context), strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(np.asarray(ts1.obs)[live], np.asarray(s.next_obs)[live])
        np.testing.assert_array_equal(np.asarray(ts1.ep_length)[live], np.asarray(ts.ep_length)[live] + 1)
        ret = np.asarray(ts.ep_return) + np.asarray(s.reward)
        np.testing.assert_array_equal(np.asarray(ts1.ep_return)[live], ret[live])
        # the step's stats are of the episodes that ended
        assert int(stats.episodes) == done.sum()
        assert float(stats.return_sum) == pytest.approx(ret[done].sum())
        assert int(stats.length_sum) == (np.asarray(ts.ep_length) + 1)[done].sum()
        assert stats.h_norm.shape == (st.agent.num_cells,)
        mixed += bool(done.any() and live.any())
        ts = ts1
    assert mixed > 0


def test_act_block_writes_its_replay_slots():
    st = static()
    cap, acts = st.buffer.capacity, st.shape.acts_per_block
    assert acts == 2
    ts = fresh(st)
    t0 = cap - 1  # the block wraps around the ring: slots cap - 1 and 0
    ts1, stats = jitted(trainer.act_block, st)(ts, jnp.int32(t0))
    assert int(ts1.env_steps) == acts * st.cfg.num_envs and int(stats.episodes) == 0
    data = ts1.buffer_state.data
    written = [cap - 1, 0]
    untouched = np.setdiff1d(np.arange(cap), written)
    for leaf in jax.tree.leaves(data):
        assert not np.asarray(leaf)[untouched].any()
    first, second = cap - 1, 0
    np.testing.assert_array_equal(data.obs[first], ts.obs)  # s_t of the first step
    assert np.asarray(data.is_first[first]).all() and not np.asarray(data.is_first[second]).any()
    # no CartPole episode ends in 2 steps: the second step starts where the first ended
    np.testing.assert_array_equal(data.obs[second], data.next_obs[first])
    np.testing.assert_array_equal(data.next_obs[second], ts1.obs)
    # context=stored: the acting-time h_{t-1}, zeros at the episode start, then the h_t
    # that the first step produced (the same key gives the same step)
    assert not np.asarray(data.context[first]).any()
    ts_first, _, _ = jitted(rollout.env_step, st)(ts)
    np.testing.assert_array_equal(data.context[second], ts_first.context.h)


def test_update_block_counts_updates_and_syncs_the_target_on_crossing():
    st = static()
    every = st.cfg.target_update_every
    ts = fresh(st)
    ts, _ = jitted(trainer.act_block, st)(ts, jnp.int32(0))
    update = jax.jit(functools.partial(trainer.update_block, st))
    written = jnp.int32(st.shape.acts_per_block)

    def same(a, b):
        return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))

    # within one target period: parameters move, the target stays
    ts1, loss, q = update(ts, written, ts.env_steps)
    assert int(ts1.num_updates) == st.shape.updates_per_block
    assert loss.shape == q.shape == (st.agent.num_cells,) and np.isfinite(loss).all()
    assert not same(ts1.params, ts.params) and same(ts1.target_params, ts.target_params)
    # a block that crosses a multiple of target_update_every copies the parameters
    ts2, _, _ = update(ts._replace(env_steps=jnp.int32(every)), written, jnp.int32(every - 8))
    assert same(ts2.target_params, ts2.params) and not same(ts2.target_params, ts.target_params)


def test_chunk_turns_block_sums_into_a_metrics_row():
    st = static()
    shape, c = st.shape, st.agent.num_cells
    ts = fresh(st)

    def block(ts, t0):  # a learner's block, by hand: one episode of return t0 per block
        one = jnp.ones((c,), jnp.float32)
        stats = BlockStats(t0.astype(jnp.float32), jnp.int32(1), jnp.float32(5.0), one * t0, one * 2.0, one * 3.0)
        return ts._replace(env_steps=ts.env_steps + shape.block_steps), stats

    index = 3
    ts1, m = trainer.chunk(st, block, True, ts, jnp.int32(index))
    bpc, acts = shape.blocks_per_chunk, shape.acts_per_block
    t0s = index * bpc * acts + acts * np.arange(bpc)  # each block's first vectorised step
    n_upd = shape.blocks_per_chunk * shape.updates_per_block
    assert int(m.env_steps) == shape.chunk_steps and int(m.episodes) == shape.blocks_per_chunk
    assert float(m.return_mean) == pytest.approx(t0s.mean()) and float(m.length_mean) == 5.0
    np.testing.assert_allclose(m.loss, 2.0 * shape.blocks_per_chunk / n_upd)
    np.testing.assert_allclose(m.q_mean, 3.0 * shape.blocks_per_chunk / n_upd)
    np.testing.assert_array_equal(m.h_norm, np.full(c, t0s.max()))
    assert float(m.epsilon) == float(st.epsilon(ts1.env_steps, ts1.hyper))
    _, warm = trainer.chunk(st, block, False, ts, jnp.int32(index))  # the warm-up: no loss, no Q
    assert np.isnan(warm.loss).all() and np.isnan(warm.q_mean).all()


def test_pqn_block_acts_through_the_shared_rollout():
    st = static(learner="pqn", rollout_steps=8, num_minibatches=4, num_epochs=2, total_steps=8192, log_interval=1024)
    shape = st.shape
    ts = fresh(st)
    ts_block, b = jax.jit(functools.partial(pqn.block, st))(ts, jnp.int32(0))
    ts_roll, steps, stats = jax.jit(functools.partial(rollout.rollout, st), static_argnums=1)(ts, shape.acts_per_block)
    assert steps.reward.shape == (shape.acts_per_block, st.cfg.num_envs)
    assert int(ts_block.env_steps) == shape.block_steps
    assert int(ts_block.num_updates) == st.cfg.num_epochs * st.cfg.num_minibatches == shape.updates_per_block
    # the block acted exactly as the shared rollout does (the epochs change only what is learnt)
    for name in ("obs", "is_first", "ep_return", "ep_length", "env_steps"):
        np.testing.assert_array_equal(getattr(ts_block, name), getattr(ts_roll, name), err_msg=name)
    total = rollout.sum_steps(stats)
    assert int(b.episodes) == int(total.episodes) and float(b.return_sum) == float(total.return_sum)
    assert b.loss_sum.shape == (st.agent.num_cells,) and np.isfinite(b.loss_sum).all()


def test_evaluation_heads_share_episodes():
    # act_on=top: the acting head is the top cell's; at eval_epsilon 0.5 the dice matter,
    # and under common random numbers the two heads still play the same episodes
    st = static(act_on="top", eval_epsilon=0.5, eval_episodes=3)
    names = st.head_names
    top = names.index(f"cell{st.agent.num_cells - 1}")
    params = fresh(st).params
    key = jax.random.key(7)
    ev = jax.jit(functools.partial(rollout.evaluate, st))(params, key)
    assert ev.returns.shape == ev.lengths.shape == (len(names), 3) and ev.greedy_returns.shape == (3,)
    np.testing.assert_array_equal(ev.returns[0], ev.returns[top])
    np.testing.assert_array_equal(ev.lengths[0], ev.lengths[top])
    assert (np.asarray(ev.lengths) <= st.cfg.eval_max_steps).all()
    # each head's episode n is the pool's episode on key n at that head's weights and
    # epsilon; the greedy row is the acting head's at epsilon 0
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, jnp.arange(3))
    play = jax.jit(functools.partial(rollout.play_episodes, st))
    for w, e, want in [(st.heads[1], 0.5, ev.returns[1]), (st.act_weights, 0.0, ev.greedy_returns)]:
        got, _, _ = play(params, jnp.broadcast_to(w, (3, st.agent.num_cells)), jnp.full((3,), e), keys)
        np.testing.assert_array_equal(got, want)
    assert not np.array_equal(ev.returns[0], ev.greedy_returns)  # epsilon 0.5 against 0: other episodes


def _pool(st, n, seed=3):
    """``n`` episodes of ``st``'s acting head at its eval_epsilon, each on its own key."""
    w = jnp.broadcast_to(st.act_weights, (n, st.agent.num_cells))
    eps = jnp.full((n,), st.cfg.eval_epsilon, jnp.float32)
    keys = jax.random.split(jax.random.key(seed), n)
    return fresh(st).params, w, eps, keys


def test_evaluation_pool_compacted_equals_uncompacted_equals_each_alone():
    # CartPole near-random (eval_epsilon 0.5): episodes of many lengths, so the pool
    # shrinks through its stages; the cap cuts the longest while others still play
    cap = 20
    st = static(eval_epsilon=0.5, eval_max_steps=cap)
    params, w, eps, keys = _pool(st, 20)
    play = jax.jit(functools.partial(rollout.play_episodes, st), static_argnums=4)
    staged = play(params, w, eps, keys, rollout.eval_stages(20, smallest=2))
    assert rollout.eval_stages(20, smallest=2) == (20, 10, 5, 3, 2)
    whole = play(params, w, eps, keys, (20,))
    for a, b in zip(staged, whole, strict=True):
        np.testing.assert_array_equal(a, b)
    ret, length, capped = (np.asarray(x) for x in staged)
    alone = [play(params, w[i : i + 1], eps[i : i + 1], keys[i : i + 1], (1,)) for i in range(20)]
    for i, (r, ln, c) in enumerate(alone):
        assert (ret[i], length[i], capped[i]) == (float(r[0]), int(ln[0]), bool(c[0])), i
    assert len(set(length.tolist())) > 4  # lengths of their own: the stages had work to do
    assert (length <= cap).all() and (length[capped] == cap).all() and 0 < capped.sum() < 10


def test_evaluation_pool_rejects_stages_that_drop_episodes():
    st = static()
    params, w, eps, keys = _pool(st, 4)
    with pytest.raises(ValueError, match="must start at the 4 episodes"):
        rollout.play_episodes(st, params, w, eps, keys, (3, 2))


def test_reward_scale_scales_what_the_learner_sees_and_no_return():
    plain, scaled = static(), static(reward_scale=0.5)
    ts = fresh(plain)
    ts_a, step_a, stats_a = jitted(rollout.env_step, plain)(ts)
    ts_b, step_b, stats_b = jitted(rollout.env_step, scaled)(fresh(plain))
    assert float(jnp.sum(step_a.reward)) > 0  # CartPole: 1 per step
    np.testing.assert_array_equal(step_b.reward, 0.5 * step_a.reward)
    np.testing.assert_array_equal(ts_b.ep_return, ts_a.ep_return)  # the env's own units
    assert stats_b.return_sum == stats_a.return_sum
