"""Baselines and variants: DQN gradients flow, parameter counts, AD switches, acting heads."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax import envs
from lfjax.agents import lf, make_agent
from lfjax.agents.accounting import accounting
from lfjax.config import make_config
from lfjax.kernels.network import Context, init_network, network_step
from lfjax.train import epsilon_greedy, make_train, policy_heads
from tests.helpers import random_batch, tiny_cfg

GAMES = {  # short name: (channels, actions)
    "breakout": (4, 3),
    "asterix": (4, 5),
    "freeway": (7, 3),
    "space_invaders": (6, 4),
    "seaquest": (10, 6),
}


@pytest.mark.parametrize("game", GAMES)
def test_dqn_minatar_param_count_by_hand(game):
    c, a = GAMES[game]
    conv = 3 * 3 * c * 16 + 16  # 16 filters 3x3, valid padding -> 8x8x16
    dense = 8 * 8 * 16 * 128 + 128
    out = 128 * a + a
    cfg = make_config(agent="dqn_minatar", env=game)
    spec = envs.make_env(game)
    assert make_agent(cfg, spec).num_params == conv + dense + out
    assert accounting(cfg, spec).num_params == conv + dense + out


@pytest.mark.parametrize("channels", [4, 10])
def test_patch_conv_is_flax_conv(channels):
    # same parameter tree and initial values, same outputs and input/kernel gradients
    import flax.linen as nn

    from lfjax.agents.dqn import PatchConv3x3

    x = jax.random.normal(jax.random.key(0), (5, 10, 10, channels))
    ref, ours = nn.Conv(16, (3, 3), strides=1, padding="VALID"), PatchConv3x3(16)
    p_ref, p_ours = ref.init(jax.random.key(1), x), ours.init(jax.random.key(1), x)
    jax.tree.map(np.testing.assert_array_equal, p_ref, p_ours)
    p = jax.tree.map(lambda k: k + 0.1 * jax.random.normal(jax.random.key(2), k.shape), p_ref)  # non-zero bias
    np.testing.assert_allclose(ours.apply(p, x), ref.apply(p, x), rtol=1e-5, atol=1e-5)

    def loss(module):
        return lambda p, x: jnp.sum(jnp.sin(module.apply(p, x)))

    g_ref = jax.grad(loss(ref), argnums=(0, 1))(p, x)
    g_ours = jax.jit(jax.grad(loss(ours), argnums=(0, 1)))(p, x)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), g_ours, g_ref)


def test_mlp_layer_norm_is_flax_layer_norm():
    # the matched DQN's LayerNorm (the cells' kernel): flax's parameter tree and values,
    # outputs and gradients, inside the MLP
    import flax.linen as nn

    from lfjax.agents import dqn

    x = jax.nn.relu(jax.random.normal(jax.random.key(0), (6, 9)))
    ref, ours = nn.LayerNorm(epsilon=1e-6), dqn.LayerNorm()
    p_ref, p_ours = ref.init(jax.random.key(1), x), ours.init(jax.random.key(1), x)
    jax.tree.map(np.testing.assert_array_equal, p_ref, p_ours)
    p = jax.tree.map(lambda a: a + 0.3 * jax.random.normal(jax.random.key(2), a.shape), p_ref)

    def loss(module):
        return lambda p, x: jnp.sum(jnp.sin(3.0 * module.apply(p, x)))

    np.testing.assert_allclose(ours.apply(p, x), ref.apply(p, x), rtol=1e-5, atol=1e-5)
    g_ref = jax.grad(loss(ref), argnums=(0, 1))(p, x)
    g_ours = jax.jit(jax.grad(loss(ours), argnums=(0, 1)))(p, x)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), g_ours, g_ref)
    mlp = dqn.MLP(widths=(8, 8), num_actions=3, layer_norm=True)
    names = jax.tree_util.tree_flatten_with_path(mlp.init(jax.random.key(3), x))[0]
    paths = {"/".join(k.key for k in path) for path, _ in names}
    assert paths >= {"params/LayerNorm_0/scale", "params/LayerNorm_1/bias"}


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_dqn_matches_lf_param_count(preset):
    spec = envs.make_env("breakout")
    n_lf = make_agent(make_config(agent="lf", preset=preset), spec).num_params
    n_dqn = make_agent(make_config(agent="dqn", preset=preset), spec).num_params
    assert abs(n_dqn - n_lf) / n_lf < 0.10
    if preset == "paper":
        # the ICLR LF network, [400, 200, 200] on 4 channels and 3 actions, counted by hand:
        # cell0 (600*400+400) + 3*(400*400+400); cell1 (600*200+200) + 3*(200*200+200);
        # cell2 (200*200+200) + 3*(200*200+200)
        assert n_lf == 240_400 + 481_200 + 120_200 + 120_600 + 40_200 + 120_600


def test_dqn_gradients_flow_through_every_layer():
    cfg = tiny_cfg(agent="dqn", dqn_layers=(8, 8, 8))
    agent = make_agent(cfg, envs.make_env("cartpole"))
    params = agent.init(jax.random.key(0))
    batch = random_batch(jax.random.key(1), 16, 1, 4, 2)
    new, _, _ = agent.update(params, params, agent.init_opt(params), batch)
    layers = params["params"]
    assert len(layers) == 4
    for name in layers:
        moved = np.asarray(new["params"][name]["kernel"] != layers[name]["kernel"])
        assert moved.any(), f"{name} got no gradient"


SWITCHES = [
    dict(input_skip=True),
    dict(recurrent=True),
    dict(layer_norm=True),
    dict(attention="ad"),
    dict(forward_connections=False),
]


@pytest.mark.parametrize("switch", SWITCHES, ids=lambda s: next(iter(s)))
def test_every_switch_changes_the_computation(switch):
    # from the seed's cell (the cpu preset turns layer_norm on), each switch flipped alone
    base = dict(agent="lf", layers=(6, 5, 4), forward_connections=True, layer_norm=False)
    x = jax.random.normal(jax.random.key(3), (5,))
    outs = []
    for cfg in (tiny_cfg(**base), tiny_cfg(**dict(base, **switch))):
        spec = lf.net_spec(cfg, 5, 3)
        params = init_network(jax.random.key(0), spec)
        ctx = Context(
            h=jnp.abs(jax.random.normal(jax.random.key(4), (3, spec.w_max)))
            * jnp.asarray(np.arange(spec.w_max)[None] < np.array(spec.widths)[:, None])
        )
        outs.append(np.asarray(network_step(params, spec, ctx, x).q))
    assert not np.allclose(outs[0], outs[1])


def test_forward_connections_off_ignores_the_context():
    cfg = tiny_cfg(agent="lf", layers=(6, 5, 4), forward_connections=False)
    spec = lf.net_spec(cfg, 5, 3)
    params = init_network(jax.random.key(0), spec)
    x = jax.random.normal(jax.random.key(3), (5,))
    q0 = network_step(params, spec, Context(h=jnp.zeros((3, 6))), x).q
    q1 = network_step(params, spec, Context(h=jnp.ones((3, 6))), x).q
    np.testing.assert_array_equal(q0, q1)


def test_acting_on_mean_versus_top_cell():
    q = jnp.array([[0.0, 3.0], [1.0, 0.0]])  # cell0 prefers a1, cell1 (top) prefers a0
    for act_on, expected in (("top", 0), ("mean", 1), ("bottom", 1)):
        _, heads = policy_heads(2, act_on, per_cell=True)
        a = epsilon_greedy(jax.random.key(0), jnp.asarray(heads[0]) @ q, 0.0)
        assert int(a) == expected
    names, heads = policy_heads(3, "mean", per_cell=True)
    assert names == ("act", "cell0", "cell1", "cell2", "mean0-1", "mean0-2")
    np.testing.assert_allclose(heads[4], [0.5, 0.5, 0.0])
    np.testing.assert_array_equal(policy_heads(3, "bottom", per_cell=False)[1], [[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="act_on='best'"):
        policy_heads(3, "best", per_cell=False)


@pytest.mark.parametrize(
    "agent,env",
    [
        ("lf", "breakout"),
        ("ad", "breakout"),
        ("dqn", "breakout"),
        ("dqn_minatar", "breakout"),
        ("lf", "cartpole"),
        ("ad", "acrobot"),
        ("dqn", "cartpole"),
    ],
)
def test_smoke_every_agent(agent, env):
    cfg = tiny_cfg(
        agent=agent,
        env=env,
        layers=(8, 8),
        total_steps=1200,
        learning_starts=400,
        log_interval=400,
        context="burn_in" if agent == "ad" else "stored",
        context_len=2,
        num_envs=4 if agent != "dqn_minatar" else 1,
    )
    out = jax.jit(make_train(cfg))(jax.random.key(0))
    assert np.all(np.isfinite(np.asarray(out.metrics.loss[-1])))
    assert out.eval.returns.shape[-1] == cfg.eval_episodes


def test_heads_share_evaluation_episodes():
    # act_on=top: the acting head is the top cell's head, so with common random
    # numbers their evaluation returns are identical, episode by episode.
    cfg = tiny_cfg(
        agent="lf",
        act_on="top",
        layers=(8, 8),
        total_steps=1200,
        learning_starts=400,
        log_interval=400,
        eval_episodes=4,
    )
    out = jax.jit(make_train(cfg))(jax.random.key(0))
    names = ("act", "cell0", "cell1", "mean0-1")
    ret = np.asarray(out.eval.returns)
    np.testing.assert_array_equal(ret[names.index("act")], ret[names.index("cell1")])


@pytest.mark.parametrize("agent", ["lf", "ad", "dqn", "dqn_minatar"])
def test_bfloat16_matmuls_take_the_float32_step_to_bfloat16_rounding(agent):
    env = envs.make_env("breakout")
    steps = {}
    for dtype in ("float32", "bfloat16"):
        cfg = tiny_cfg(agent=agent, env="breakout", layers=(16, 8), matmul_dtype=dtype, lr=1e-3)
        a = make_agent(cfg, env)
        params = a.init(jax.random.key(0))
        ctx = (a.num_cells, max(cfg.layers)) if a.context_shape else None
        batch = random_batch(jax.random.key(1), 16, a.seq_len, env.obs_dim, env.num_actions, ctx)
        batch = batch._replace(obs=jnp.abs(batch.obs), next_obs=jnp.abs(batch.next_obs))
        new, _, m = jax.jit(a.update)(params, params, a.init_opt(params), batch)
        assert np.all(np.isfinite(np.asarray(m.loss)))
        moved = jax.tree.map(lambda n, p: np.ravel(n - p), new, params)
        steps[dtype] = np.concatenate(jax.tree.leaves(moved))
    f32, bf16 = steps["float32"], steps["bfloat16"]
    cos = f32 @ bf16 / np.linalg.norm(f32) / np.linalg.norm(bf16)
    assert cos > 0.99, f"the bfloat16 step points elsewhere (cosine {cos:.4f})"
    assert np.any(f32 != bf16), "matmul_dtype=bfloat16 changed nothing"


@pytest.mark.parametrize("learner", ["replay", "pqn"])
def test_a_stack_without_the_loop_acting_on_its_bottom_cell_trains_it_as_a_lone_cell(learner):
    # Cell 0 of a stack without forward connections reads only the observation and learns
    # from its own loss; acting on it, the cells above change nothing it sees. So it must
    # train bit for bit as one cell of its width: no error, and no data, crosses from above.
    kw = dict(agent="lf", learner=learner, forward_connections=False, recurrent=False, act_on="bottom")
    kw.update(total_steps=1200, learning_starts=400, log_interval=400)
    if learner == "pqn":
        kw.update(num_envs=4, rollout_steps=8, num_minibatches=2, num_epochs=1)
    outs = {
        n: jax.jit(make_train(tiny_cfg(layers=layers, **kw)))(jax.random.key(3))
        for n, layers in (("stack", (8, 6, 6)), ("lone", (8,)))
    }
    stack, lone = outs["stack"], outs["lone"]
    assert np.isfinite(np.asarray(lone.metrics.return_mean)).any()
    np.testing.assert_array_equal(np.asarray(stack.metrics.return_mean), np.asarray(lone.metrics.return_mean))
    np.testing.assert_array_equal(np.asarray(stack.metrics.loss[:, 0]), np.asarray(lone.metrics.loss[:, 0]))
    np.testing.assert_array_equal(np.asarray(stack.eval.returns[0]), np.asarray(lone.eval.returns[0]))
    # and the cells above did learn something of their own (not a stack of copies)
    assert not np.array_equal(np.asarray(stack.metrics.loss[:, 1]), np.asarray(stack.metrics.loss[:, 0]))
