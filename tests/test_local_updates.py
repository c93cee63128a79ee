"""No error signal crosses cells; the vmapped update equals a per-cell loop."""

import dataclasses

import jax
import numpy as np
import pytest

from lfjax.agents import lf
from lfjax.config import make_config
from lfjax.kernels.network import init_network, out_masks, stack_cells
from tests.helpers import random_batch, tiny_cfg

CASES = [
    dict(agent="lf", context="stored"),
    dict(agent="lf", context="burn_in", context_len=3, double_q=True, q_scale=True),
    dict(agent="ad", context="stored", loss="huber"),
    dict(agent="ad", context="burn_in", context_len=3),
]


def setup(case, obs_dim=5, num_actions=3):
    cfg = tiny_cfg(**case)
    spec = lf.net_spec(cfg, obs_dim, num_actions)
    params = init_network(jax.random.key(0), spec)
    target = init_network(jax.random.key(1), spec)
    s = 1 if cfg.context == "stored" else cfg.context_len + 1
    ctx_shape = (spec.num_cells, spec.w_max) if cfg.context == "stored" else None
    batch = random_batch(jax.random.key(2), 8, s, obs_dim, num_actions, ctx_shape)
    return cfg, spec, params, target, batch


# bfloat16 operands: the kernel's own backward (lfjax.kernels.dense) is what the Jacobian goes through
BF16_CASES = [dict(agent="lf", context="stored", matmul_dtype="bfloat16"), dict(agent="ad", matmul_dtype="bfloat16")]


@pytest.mark.parametrize("case", CASES + BF16_CASES, ids=lambda c: "-".join(map(str, c.values())))
def test_no_gradient_crosses_cells(case):
    cfg, spec, params, target, batch = setup(case)

    def losses(p):
        return lf.network_losses(p, target, spec, batch, cfg.gamma, cfg.double_q, cfg.context, cfg.loss)

    jac = jax.jacrev(losses)(params)  # leaves [L (loss), L (param slice), ...]
    L = spec.num_cells
    for name, j in jac.items():
        for l in range(L):
            for k in range(L):
                block = np.asarray(j[l, k])
                if l != k:
                    assert np.all(block == 0.0), f"d loss_{l} / d {name}[{k}] is not exactly zero"
        # every cell does learn from its own loss
        for l in range(L):
            if name in ("w_in", "w_q", "w_z1", "q_log_scale"):
                assert np.any(np.asarray(j[l, l]) != 0.0), f"d loss_{l} / d {name}[{l}] is all zero"

    # the vmapped local gradients are exactly the diagonal blocks
    u, a, y = lf.prepare(params, target, spec, batch, cfg.gamma, cfg.double_q, cfg.context)
    grads, loss, _ = lf.local_grads(params, spec, u, a, y, cfg.loss)
    np.testing.assert_allclose(loss, losses(params), rtol=1e-5, atol=1e-6)
    for name, j in jac.items():
        diag = np.stack([np.asarray(j[l, l]) for l in range(L)])
        np.testing.assert_allclose(grads[name], diag, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("layers", [(4, 4, 4), (6, 4, 3)], ids=["equal", "different"])
@pytest.mark.parametrize("jit", [False, True])
def test_vmapped_equals_looped(layers, jit):
    cfg, spec, params, target, batch = setup(dict(agent="lf", layers=layers))
    u, a, y = lf.prepare(params, target, spec, batch, cfg.gamma, cfg.double_q, cfg.context)
    f_v, f_l = lf.local_grads, lf.local_grads_looped
    if jit:
        f_v = jax.jit(f_v, static_argnums=(1, 5))
        f_l = jax.jit(f_l, static_argnums=(1, 5))
    gv, lv, qv = f_v(params, spec, u, a, y, cfg.loss)
    gl, ll, ql = f_l(params, spec, u, a, y, cfg.loss)
    np.testing.assert_allclose(lv, ll, rtol=1e-6)
    np.testing.assert_allclose(qv, ql, rtol=1e-6)
    for name in gv:
        np.testing.assert_allclose(gv[name], gl[name], rtol=1e-5, atol=1e-7)


def test_update_changes_only_real_weights():
    cfg, spec, params, target, batch = setup(dict(agent="lf"))
    agent = lf.make_lf_agent(cfg, 5, 3)
    params, target = (init_network(jax.random.key(k), spec, "cells") for k in (0, 1))
    opt_state = agent.init_opt(params)
    new, _, m = agent.update(params, target, opt_state, batch)
    new, params = stack_cells(new, spec), stack_cells(params, spec)
    assert m.loss.shape == (3,) and np.all(np.isfinite(m.loss))
    # every cell moved; padding (cell 2 has 3 of 6 units) stayed exactly zero
    for l in range(3):
        assert np.any(np.asarray(new["w_in"][l] != params["w_in"][l]))
    np.testing.assert_array_equal(new["w_in"][2][:, 3:], 0.0)
    np.testing.assert_array_equal(new["w_q"][1][:, 4:, :], 0.0)


@pytest.mark.parametrize("attention", ["lf", "ad"])
def test_unpadded_loop_equals_vmapped_update(attention):
    """layer_update=loop (each cell at its own widths) gives the vmapped update's numbers."""
    from lfjax.agents.lf import local_grads, local_grads_unpadded

    spec = lf.net_spec(
        make_config(layers=(12, 8, 5), attention=attention, layer_norm=attention == "ad", num_heads=2), 7, 3
    )
    params = init_network(jax.random.key(3), spec)
    batch = random_batch(jax.random.key(4), 16, 1, 7, 3, (spec.num_cells, spec.w_max))
    u, a, y = lf.prepare(params, params, spec, batch, 0.99, False, "stored")
    g_v, l_v, q_v = jax.jit(lambda p: local_grads(p, spec, u, a, y, "mse"))(params)
    g_l, l_l, q_l = jax.jit(lambda p: local_grads_unpadded(p, spec, u, a, y, "mse"))(params)
    g_l = stack_cells(g_l, spec)
    np.testing.assert_allclose(l_l, l_v, rtol=1e-5)
    np.testing.assert_allclose(q_l, q_v, rtol=1e-5, atol=1e-7)
    for k in g_v:
        np.testing.assert_allclose(g_l[k], g_v[k], rtol=1e-4, atol=1e-6, err_msg=k)
    # the padding's gradients are exactly zero in both
    m = out_masks(spec)
    assert np.all(np.asarray(g_l["w_in"])[m[:, None, :].repeat(spec.d_in_max, 1) == 0] == 0)


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(map(str, c.values())))
def test_fused_update_equals_vmapped_update(case):
    """layer_update=fused (gradients from the targets' forward, per-cell optimiser
    state) takes the vmapped update's steps: three updates, params and metrics."""
    cfg, spec, params, target, batch = setup(dict(case, max_grad_norm=0.5))
    agents = {k: lf.make_lf_agent(dataclasses.replace(cfg, layer_update=k), 5, 3) for k in ("vmap", "fused")}
    out = {}
    for k, agent in agents.items():
        layout = lf.layout_of(dataclasses.replace(cfg, layer_update=k))
        p0, t0 = (init_network(jax.random.key(i), spec, layout) for i in (0, 1))
        p, s = p0, agent.init_opt(p0)
        step = jax.jit(lambda p, s, agent=agent, t0=t0: agent.update(p, t0, s, batch))
        for _ in range(3):
            p, s, m = step(p, s)
        out[k] = (p if layout == "stacked" else stack_cells(p, spec), m)
    (p_v, m_v), (p_f, m_f) = out["vmap"], out["fused"]
    np.testing.assert_allclose(m_f.loss, m_v.loss, rtol=1e-5)
    np.testing.assert_allclose(m_f.q_mean, m_v.q_mean, rtol=1e-5, atol=1e-7)
    for k in p_v:
        assert p_f[k].shape == p_v[k].shape
        np.testing.assert_allclose(p_f[k], p_v[k], rtol=1e-5, atol=1e-6, err_msg=k)
    # and it did move: the three updates are not a no-op
    assert any(np.any(np.asarray(p_f[k] != params[k])) for k in params)
    # the padding is still exactly zero
    np.testing.assert_array_equal(np.asarray(p_f["w_in"])[2][:, 3:], 0.0)


@pytest.mark.parametrize("agent", ["lf", "ad"])
def test_a_net_without_context_samples_single_steps_with_the_same_numbers(agent):
    """forward_connections=false recurrent=false: no cell reads the past, so a burn-in
    would run the stack over 10 steps for nothing: the agent samples single steps
    (nothing stored, nothing burnt in), and its inputs and targets are the burn-in's."""
    from lfjax.agents import make_agent
    from lfjax.envs import make_env

    case = dict(agent=agent, context="burn_in", context_len=3, forward_connections=False, recurrent=False)
    cfg, spec, params, target, batch = setup(case)
    assert not spec.has_context and lf.context_mode(cfg, spec) == "none"
    a = make_agent(cfg, make_env(cfg.env))
    assert (a.seq_len, a.context_shape) == (1, None)
    burnt = lf.prepare(params, target, spec, batch, 0.99, True, "burn_in")
    last = jax.tree.map(lambda x: x[:, -1:], batch)
    single = lf.prepare(params, target, spec, last, 0.99, True, "none")
    for x, y in zip(burnt, single, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)
    # a net that does read the past keeps its context mode
    cfg_ctx, spec_ctx, *_ = setup(dict(case, forward_connections=True))
    assert lf.context_mode(cfg_ctx, spec_ctx) == "burn_in"
