"""learner=pqn: the lambda-return kernel by hand, per-cell targets, no gradient across
cells, what a cell's inputs are in the epochs, probes learned, resume, the CLI."""

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax.agents import lf
from lfjax.config import ConfigError, make_config, run_shape
from lfjax.kernels import losses
from lfjax.kernels.network import Context, init_network, network_step, out_masks, stack_cells
from lfjax.learners import pqn, rollout, trainer
from lfjax.probes import ConstantReward, TwoStepChain, probe_spec
from lfjax.train import main, make_trainer
from tests.helpers import tiny_cfg
from tests.test_probes import q_along_episode

# ---------------------------------------------------------------------------
# The kernel
# ---------------------------------------------------------------------------

R = jnp.array([1.0, 2.0, 3.0, 4.0])
V = jnp.array([10.0, 20.0, 30.0, 40.0])  # max_a Q of the state after each step
NO = jnp.zeros(4, bool)
AT_1 = jnp.array([False, True, False, False])


@pytest.mark.parametrize("jit", [False, True])
def test_lambda_returns_hand_values(jit):
    f = jax.jit(losses.lambda_returns) if jit else losses.lambda_returns
    # gamma 0.9, lambda 0.5, no episode end: G3 = 4 + .9*40 = 40 (the rollout's end
    # bootstraps), G2 = 3 + .9*(.5*30 + .5*40) = 34.5, G1 = 2 + .9*(10 + 17.25) =
    # 26.525, G0 = 1 + .9*(5 + 13.2625) = 17.43625
    np.testing.assert_allclose(f(R, jnp.full(4, 0.9), V, 0.5), [17.43625, 26.525, 34.5, 40.0], rtol=1e-6)
    # lambda 0: the one-step targets r + gamma v
    np.testing.assert_allclose(f(R, jnp.full(4, 0.9), V, 0.0), R + 0.9 * V, rtol=1e-6)

    # Q version: q_t [T, A] whose max is V
    g = jax.jit(losses.q_lambda_returns) if jit else losses.q_lambda_returns
    q = jnp.stack([V, V - 5.0], axis=1)
    # terminated at t=1: G1 = r1 = 2 (no bootstrap), G0 = 1 + .9*(5 + .5*2) = 6.4
    term = g(R, losses.discount(0.9, AT_1), q, 0.5, AT_1)
    np.testing.assert_allclose(term, [6.4, 2.0, 34.5, 40.0], rtol=1e-6)
    # truncated at t=1: bootstraps on the final observation's value, G1 = 2 + .9*20 = 20,
    # and the return does not run into the next episode: G0 = 1 + .9*(5 + .5*20) = 14.5
    trunc = g(R, losses.discount(0.9, NO), q, 0.5, AT_1)
    np.testing.assert_allclose(trunc, [14.5, 20.0, 34.5, 40.0], rtol=1e-6)
    # no end: the same as the value version
    np.testing.assert_allclose(g(R, jnp.full(4, 0.9), q, 0.5, NO), [17.43625, 26.525, 34.5, 40.0], rtol=1e-6)


def test_kernel_shape_checks():
    with pytest.raises(AssertionError):
        losses.lambda_returns(R, jnp.full(3, 0.9), V, 0.5)
    with pytest.raises(AssertionError):
        losses.q_lambda_returns(R, jnp.full(4, 0.9), V, 0.5, NO)  # q_t must be [T, A]


def test_each_cell_bootstraps_on_its_own_q():
    key = jax.random.key(0)
    t, e, c, a = 5, 3, 3, 2
    k = jax.random.split(key, 4)
    r = jax.random.normal(k[0], (t, e))
    term = jax.random.bernoulli(k[1], 0.2, (t, e))
    trunc = jax.random.bernoulli(k[2], 0.2, (t, e)) & ~term
    q = jax.random.normal(k[3], (t, e, c, a))
    y = pqn.cell_lambda_targets(r, term, trunc, q, 0.9, 0.65)
    assert y.shape == (t, e, c)
    ei, ci = 1, 2  # one env's one cell, by the kernel directly
    want = losses.q_lambda_returns(
        r[:, ei], losses.discount(0.9, term[:, ei]), q[:, ei, ci], 0.65, term[:, ei] | trunc[:, ei]
    )
    np.testing.assert_allclose(y[:, ei, ci], want, rtol=1e-6)
    # another cell's Q-values change nothing in cell 0's targets
    y2 = pqn.cell_lambda_targets(r, term, trunc, q.at[:, :, 1:].add(7.0), 0.9, 0.65)
    np.testing.assert_array_equal(y2[:, :, 0], y[:, :, 0])
    # and the cells' own do (except on terminal steps, whose target is r_t)
    live = np.asarray(~term)[:, :, None].repeat(c - 1, 2)
    assert np.all((np.asarray(y2[:, :, 1:]) != np.asarray(y[:, :, 1:]))[live])


# ---------------------------------------------------------------------------
# The update: local, and what its inputs are
# ---------------------------------------------------------------------------


def fit_setup(agent="lf", layer_update="vmap", b=8, obs_dim=5, num_actions=3):
    """A minibatch as the epochs see it (numpy draws: no eager op compilations)."""
    cfg = tiny_cfg(agent=agent, learner="pqn", layer_update=layer_update, num_heads=2, layers=(6, 4, 3))
    spec = lf.net_spec(cfg, obs_dim, num_actions)
    rng = np.random.default_rng(1)
    obs = jnp.asarray(rng.normal(size=(b, obs_dim)), jnp.float32)
    h = np.abs(rng.normal(size=(b, spec.num_cells, spec.w_max))) * out_masks(spec)  # acting-time h_{t-1}
    a = jnp.asarray(rng.integers(0, num_actions, b), jnp.int32)
    y = jnp.asarray(rng.normal(size=(b, spec.num_cells)), jnp.float32)
    return cfg, spec, obs, Context(h=jnp.asarray(h, jnp.float32)), a, y


init_net = jax.jit(init_network, static_argnums=(1, 2))


def test_no_gradient_crosses_cells():
    # LF's cell (AD's cells are local under the same stack: tests/test_local_updates.py)
    cfg, spec, obs, ctx, a, y = fit_setup("lf")
    params = init_net(jax.random.key(0), spec, "stacked")

    def cell_losses(p):
        return lf.network_losses_fixed_targets(p, spec, obs, ctx, a, y, cfg.loss)

    jac = jax.jit(jax.jacrev(cell_losses))(params)
    L = spec.num_cells
    for name, j in jac.items():
        for l in range(L):
            for k in range(L):
                if l != k:
                    assert np.all(np.asarray(j[l, k]) == 0.0), f"d loss_{l} / d {name}[{k}] is not exactly zero"
    # the fit's local gradients are exactly the diagonal blocks
    local = jax.jit(lambda p: lf.local_grads(p, spec, lf.fit_inputs(p, spec, obs, ctx), a, y, cfg.loss))
    grads, loss, _ = local(params)
    np.testing.assert_allclose(loss, jax.jit(cell_losses)(params), rtol=1e-5, atol=1e-6)
    for name, j in jac.items():
        diag = np.stack([np.asarray(j[l, l]) for l in range(L)])
        np.testing.assert_allclose(grads[name], diag, rtol=1e-4, atol=1e-6, err_msg=name)


def test_fit_same_step_for_every_layer_update():
    """fit under vmap, loop and fused: the same two steps (params and metrics)."""
    cfg, spec, obs, ctx, a, y = fit_setup("lf")
    out = {}
    for mode in ("vmap", "loop", "fused"):
        c = dataclasses.replace(cfg, layer_update=mode)
        agent = lf.make_lf_agent(c, 5, 3)
        p = init_net(jax.random.key(0), spec, lf.layout_of(c))
        s = agent.init_opt(p)
        for _ in range(2):
            p, s, m = jax.jit(agent.fit)(p, s, obs, ctx, a, y)
        out[mode] = (p if isinstance(p, dict) else stack_cells(p, spec), m)
    for mode in ("loop", "fused"):
        np.testing.assert_allclose(out[mode][1].loss, out["vmap"][1].loss, rtol=1e-5)
        for k in out["vmap"][0]:
            np.testing.assert_allclose(out[mode][0][k], out["vmap"][0][k], rtol=1e-5, atol=1e-6, err_msg=k)


def test_epoch_inputs_context_kept_below_recomputed():
    """In the epochs a cell's h_{t-1} input is the rollout's (kept); its input from the
    cell below is h_t^{l-1} recomputed with the current parameters."""
    cfg, spec, obs, ctx, a, y = fit_setup("lf")
    rollout_params = init_net(jax.random.key(0), spec, "stacked")
    current = init_net(jax.random.key(5), spec, "stacked")  # the parameters have moved since acting
    u = lf.fit_inputs(current, spec, obs, ctx)
    h_now = jax.vmap(network_step, in_axes=(None, None, 0, 0))(current, spec, ctx, obs).h
    h_then = jax.vmap(network_step, in_axes=(None, None, 0, 0))(rollout_params, spec, ctx, obs).h
    w = spec.widths
    for l in range(spec.num_cells):
        blocks = dict(spec.input_parts(l))
        off = 0
        for name, n in spec.input_parts(l):
            got = u[:, l, off : off + n]
            if name == "below" and l > 0:
                np.testing.assert_allclose(got, h_now[:, l - 1, :n], rtol=1e-6)
                assert not np.allclose(got, h_then[:, l - 1, :n])
            if name == "above_tm1":
                np.testing.assert_array_equal(got, ctx.h[:, l + 1, : w[l + 1]])  # as acted, not recomputed
            off += n
        assert off == sum(blocks.values())


# ---------------------------------------------------------------------------
# Through the harness
# ---------------------------------------------------------------------------

PQN_PROBE = dict(
    learner="pqn",
    layers=(16, 16),
    num_envs=8,
    rollout_steps=8,
    num_minibatches=4,
    num_epochs=2,
    total_steps=8192,
    log_interval=1024,
    lr=3e-3,
    eps_start=1.0,
    eps_end=1.0,  # uniform behaviour
    sticky_prob=0.0,
    layer_norm=False,  # the seed's cell, as in tests/test_probes.py
)


@functools.cache
def probe_trainer(env: str, **kw):
    """(cfg, spec, trainer, jitted chunk): the probe tests and the resume test share compilations."""
    gamma, max_steps, probe = (0.9, 100, TwoStepChain()) if env == "chain" else (0.5, 4, ConstantReward())
    cfg = tiny_cfg(agent="lf", gamma=gamma, **dict(PQN_PROBE, **kw))
    spec = probe_spec(probe, max_steps=max_steps)
    t = make_trainer(cfg, spec)
    return cfg, spec, t, jax.jit(t.train_chunk)


def run_probe(env: str, **kw):
    """The whole run chunk by chunk (as the CLI drives it): final parameters."""
    cfg, spec, t, chunk = probe_trainer(env, **kw)
    ts = jax.jit(t.init)(jax.random.key(0))
    for c in range(t.shape.num_chunks):
        ts, _ = chunk(ts, c)
    return cfg, spec, ts.params


@pytest.mark.parametrize("agent", ["lf", "ad", "dqn"])
def test_next_state_q_is_the_forward_over_next_states(agent):
    # CartPole played at random, cut at 12 steps: a 32-step rollout has episodes that
    # terminate, that are truncated (up to 3 per env) and that run on past its end
    cfg = tiny_cfg(
        agent=agent, learner="pqn", max_episode_steps=12, num_envs=6, rollout_steps=32, num_minibatches=4,
        eps_start=1.0, eps_end=1.0, total_steps=6 * 32 * 4, log_interval=6 * 32,
    )  # fmt: skip
    st = rollout.make_static(cfg)
    assert pqn.truncation_gathers(st) == 3
    ts = jax.jit(functools.partial(trainer.init_state, st))(jax.random.key(3))
    _, ro, _ = jax.jit(functools.partial(rollout.rollout, st, num_steps=32))(ts)
    ended = np.asarray(ro.terminated | ro.truncated)
    assert np.asarray(ro.terminated)[:-1].any() and np.asarray(ro.truncated & ~ro.terminated)[:-1].any()
    assert (ended[:-1].sum(0) >= 2).any()  # some env ends more than once inside the rollout
    got = jax.jit(functools.partial(pqn.next_state_q, st))(ts.params, ro)
    forward = jax.vmap(functools.partial(rollout.q_batch, st.agent), in_axes=(None, 0, 0))
    want = forward(ts.params, ro.next_context, ro.next_obs)[0]
    read = ~np.asarray(ro.terminated)  # a terminal step's entry is never read (discount 0)
    # the same products at batch E against T x E: float rounding only (AD's row
    # standardisation amplifies it to ~3e-5); a misplaced state is off by O(1)
    np.testing.assert_allclose(np.asarray(got)[read], np.asarray(want)[read], rtol=1e-4, atol=1e-4)


def test_truncation_gathers_bound():
    def gathers(**kw):
        return pqn.truncation_gathers(rollout.make_static(tiny_cfg(learner="pqn", num_minibatches=4, **kw)))

    assert gathers(max_episode_steps=12, rollout_steps=32) == 3  # truncations at t = 11, 23 (and 35 > 30)
    assert gathers(max_episode_steps=31, rollout_steps=32) == 1
    assert gathers(env="breakout", rollout_steps=32) == 1  # no cap: at most the one never reached


@pytest.mark.parametrize("lam", [0.0, 1.0])
def test_two_step_chain(lam):
    # lambda 0: one-step Q-learning, Q*(s1) = [1, 0.5], Q*(s0, .) = gamma.
    # lambda 1: Monte Carlo returns of the uniform behaviour policy: Q(s1) is the same,
    # Q(s0, .) = gamma * (1 + 0.5) / 2 (every rollout ends at s1's terminal step).
    gamma = 0.9
    cfg, spec, params = run_probe("chain", td_lambda=lam)
    q0, q1 = q_along_episode(cfg, spec, params, 2)
    np.testing.assert_allclose(q1, np.broadcast_to([1.0, 0.5], q1.shape), atol=0.05)
    want_s0 = gamma if lam == 0.0 else gamma * 0.75
    np.testing.assert_allclose(q0, np.full(q0.shape, want_s0), atol=0.05)


def test_truncation_bootstraps():
    # r = 1 forever, cut every 4 steps by the time limit, gamma 0.5, lambda 0.65:
    # bootstrapping through the truncation gives Q = 2 everywhere; treating it as a
    # terminal would give 1.6 (the same state at every step: Q = (3/4)(1 + Q/2) + 1/4).
    # Without forward connections the state is the same at every step: with them the
    # final observation is seen in a context no step trains (h after 4 steps), whose Q
    # the bootstrap chains back (2.02 ... 2.32 along the episode in this budget).
    cfg, spec, params = run_probe("constant", td_lambda=0.65, forward_connections=False)
    for q in q_along_episode(cfg, spec, params, 4):
        np.testing.assert_allclose(q, 2.0, atol=0.05)


def test_resume_round_trip_is_exact(tmp_path):
    """A pqn state (no replay, no target network) through the checkpoint file and back
    continues exactly as the uninterrupted run."""
    from lfjax.io.store import load_state, save_state

    _, _, t, chunk = probe_trainer("chain", td_lambda=0.0)  # the lambda-0 probe's compilation
    init = jax.jit(t.init)
    ts = init(jax.random.key(0))
    ts, _ = chunk(ts, 0)
    ts, _ = chunk(ts, 1)

    def host(s):
        return jax.tree.map(np.asarray, s._replace(key=jax.random.key_data(s.key)))

    save_state(tmp_path, host(ts), 2)
    got, n = load_state(tmp_path, host(init(jax.random.key(9))))
    assert n == 2
    back = jax.tree.map(jnp.asarray, got)
    back = back._replace(key=jax.random.wrap_key_data(back.key))
    a, b = ts, back
    for c in (2, 3):
        a, ma = chunk(a, c)
        b, mb = chunk(b, c)
    for x, z in zip(jax.tree.leaves(host(a)), jax.tree.leaves(host(b)), strict=True):
        np.testing.assert_array_equal(x, z)
    np.testing.assert_array_equal(ma.loss, mb.loss)


def test_config():
    cfg = make_config(env="breakout", learner="pqn")
    # PQN's published MinAtar settings
    assert (cfg.num_envs, cfg.rollout_steps, cfg.num_epochs, cfg.num_minibatches) == (128, 32, 2, 32)
    assert (cfg.optimizer, cfg.lr, cfg.lr_decay, cfg.max_grad_norm) == ("radam", 5e-4, "linear", 10.0)
    assert (cfg.gamma, cfg.td_lambda, cfg.layer_norm, cfg.eps_end, cfg.eps_fraction) == (0.99, 0.65, True, 0.05, 0.1)
    assert cfg.total_steps == 10_000_000
    s = run_shape(cfg)
    assert s.warmup_chunks == 0 and s.block_steps == 128 * 32 and s.updates_per_block == 64
    # a user's key still wins; the replay learner is untouched
    assert make_config(env="breakout", learner="pqn", num_envs=64).num_envs == 64
    assert make_config(env="breakout").learner == "replay" and make_config(env="breakout").num_envs == 16
    with pytest.raises(ConfigError, match="learner='sgd' is not accepted; choose one of: replay, pqn"):
        make_config(learner="sgd")
    with pytest.raises(ConfigError, match="num_minibatches=3 must divide"):
        make_config(env="breakout", learner="pqn", num_minibatches=3)
    # what needs a replay or a target network is refused, not ignored
    with pytest.raises(ConfigError, match="double_q=true needs a target network; learner=pqn has none"):
        make_config(env="breakout", learner="pqn", double_q=True)
    with pytest.raises(ConfigError, match="learner=pqn keeps the rollout's context"):
        make_config(env="breakout", learner="pqn", context="burn_in")


def test_cli_smoke(tmp_path, capsys):
    """``python -m lfjax.train env=cartpole learner=pqn ...``, through its entry
    (``lfjax.train.main``) in this process: outputs, and a bad value's one-line error."""
    out = tmp_path / "run"
    args = [
        "env=cartpole",
        "learner=pqn",
        "total_steps=2048",
        "num_envs=8",
        "rollout_steps=16",
        "num_epochs=2",
        "num_minibatches=4",
        "layers=[8,8]",
        "eval_episodes=2",
        "eval_max_steps=50",
        "eval_per_cell=false",
        "progress=false",
    ]
    assert main([*args, f"out={out}"]) == 0
    assert "final_return" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["total_steps"] == 2048 and len(summary["train_return"]) == 1
    assert summary["eps_anneal_env_steps"][0] == 0  # no warm-up
    assert summary["num_updates"] == 2048 // (8 * 16) * 2 * 4
    assert json.loads((out / "config.json").read_text())["learner"] == "pqn"
    assert main(["learner=pqn", "num_minibatches=7"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "num_minibatches=7 must divide rollout_steps*num_envs=4096" in err
