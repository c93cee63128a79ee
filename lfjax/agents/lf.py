"""Local-Forward (LF) and Artificial Dopamine (AD) agents.

Both are a stack of cells trained by per-cell TD losses; they differ only in
the cell (:class:`lfjax.kernels.cells.CellSpec`) and the input wiring
(:class:`lfjax.kernels.network.NetSpec`), chosen by config before tracing.

The update (DESIGN 1.3, 1.4):

1. one forward pass of the online stack over s_t gives every cell's input
   ``u [B, L, D_in]`` (constants: they carry no gradient);
2. every cell's own TD target from its own prediction of s_{t+1} under its
   own target parameters (double Q optional) ``y [B, L]``;
3. the L local losses are independent functions of L disjoint parameter
   slices, so one ``jax.vmap(jax.value_and_grad(cell_loss))`` over the layer
   axis gives all L gradients at once; the optimiser is vmapped too, so
   nothing (not even global-norm clipping) couples the cells.

``layer_update`` picks how step 3 runs (same numbers, tested): ``vmap`` as
above, on the stacked parameter layout; ``loop``, cell by cell at each cell's
own widths; ``fused``, cell by cell with each gradient taken from the vjp of
step 1's forward (see :func:`fused_grads`). ``loop`` and ``fused`` keep the
parameters and the optimiser state per cell (the ``cells`` layout of
:mod:`lfjax.kernels.network`).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from lfjax.agents.base import Agent, UpdateMetrics, apply_updates, make_optimizer, mean_over_shards
from lfjax.kernels import losses
from lfjax.kernels.cells import CellSpec, cell_apply, init_cell
from lfjax.kernels.network import (
    Context,
    NetSpec,
    burn_in,
    cell_input,
    cells_of,
    init_network,
    network_step,
    out_masks,
    zero_context,
)
from lfjax.kernels.replay import Transition


def net_spec(cfg, obs_dim: int, num_actions: int) -> NetSpec:
    return NetSpec(
        widths=tuple(cfg.layers),
        obs_dim=obs_dim,
        cell=CellSpec(
            num_actions=num_actions,
            attention=cfg.attention,
            layer_norm=cfg.layer_norm,
            num_heads=cfg.num_heads,
            scaled_q=cfg.scaled_q,
            q_scale=cfg.q_scale,
            matmul_dtype=cfg.matmul_dtype,
        ),
        forward=cfg.forward_connections,
        input_skip=cfg.input_skip,
        recurrent=cfg.recurrent,
        context_init=cfg.context_init,
    )


def num_params(spec: NetSpec) -> int:
    """Trainable parameters of the unpadded cells."""
    total = 0
    for l, w in enumerate(spec.widths):
        shapes = jax.eval_shape(partial(init_cell, d_in=spec.input_dim(l), width=w, spec=spec.cell), jax.random.key(0))
        total += sum(int(jnp.prod(jnp.array(s.shape))) for s in jax.tree.leaves(shapes))
    return total


# ---------------------------------------------------------------------------
# Pieces of the update (pure, batched over B)
# ---------------------------------------------------------------------------


def sampled_context(params, spec: NetSpec, batch: Transition, mode: str) -> Context:
    """h_{t-1} for the last step of each sampled window: ``[B, L, W_max]``
    (``mode`` ``none``: a net that reads no context, zeros that no cell reads)."""
    if mode == "none":
        return Context(h=jnp.zeros((batch.obs.shape[0], spec.num_cells, spec.w_max), jnp.float32))
    if mode == "stored":
        h = batch.context[:, -1].astype(jnp.float32)
    else:
        obs = batch.obs[:, :-1].astype(jnp.float32)
        h = jax.vmap(burn_in, in_axes=(None, None, 0, 0))(params, spec, obs, batch.is_first[:, :-1]).h
    # A window's last step may start an episode: its context is zero.
    return Context(h=jnp.where(batch.is_first[:, -1, None, None], 0.0, h))


def cell_targets(params, target_params, spec: NetSpec, ctx_t: Context, batch: Transition, gamma: float, double_q: bool):
    """Every cell's TD target ``y [B, L]`` from its own prediction of s_{t+1}.

    ``ctx_t`` is the online h_t (the context s_{t+1} is seen in).
    """
    step = jax.vmap(network_step, in_axes=(None, None, 0, 0))
    x_t1 = batch.next_obs[:, -1].astype(jnp.float32)
    r_t = batch.reward[:, -1]
    discount_t = losses.discount(gamma, batch.terminated[:, -1])
    q_t_value = step(target_params, spec, ctx_t, x_t1).q  # [B, L, A]
    if double_q:
        q_t_sel = step(params, spec, ctx_t, x_t1).q
        per_cell = jax.vmap(losses.double_q_target, in_axes=(None, None, 0, 0))
        y = jax.vmap(per_cell)(r_t, discount_t, q_t_value, q_t_sel)
    else:
        per_cell = jax.vmap(losses.q_learning_target, in_axes=(None, None, 0))
        y = jax.vmap(per_cell)(r_t, discount_t, q_t_value)
    return jax.lax.stop_gradient(y)


def cell_loss(p_l, u_l, a_tm1, y_l, mask_l, cell: CellSpec, loss_kind: str):
    """Cell l's local loss: ``u_l [B, D_in]``, ``a_tm1 [B]``, ``y_l [B]``, ``mask_l [W]``."""
    q_tm1 = cell_apply(p_l, u_l, cell, mask_l)[1]  # [B, A]
    td = jax.vmap(losses.td_error)(q_tm1, a_tm1, y_l)
    q_taken = jnp.take_along_axis(q_tm1, a_tm1[:, None], axis=1)[:, 0]
    return jnp.mean(losses.td_loss(td, loss_kind)), jnp.mean(q_taken)


def local_grads(params, spec: NetSpec, u, a_tm1, y, loss_kind: str):
    """All L local gradients in one vmap over the layer axis.

    ``u [B, L, D_in]``, ``y [B, L]`` -> grads (like ``params``), loss [L], q_mean [L].
    """
    fn = jax.value_and_grad(partial(cell_loss, cell=spec.cell, loss_kind=loss_kind), has_aux=True)
    (loss, q_mean), grads = jax.vmap(fn, in_axes=(0, 1, None, 1, 0))(params, u, a_tm1, y, jnp.asarray(out_masks(spec)))
    return grads, loss, q_mean


def local_grads_looped(params, spec: NetSpec, u, a_tm1, y, loss_kind: str):
    """The same as :func:`local_grads`, one cell at a time (tests, benchmarks)."""
    fn = jax.value_and_grad(partial(cell_loss, cell=spec.cell, loss_kind=loss_kind), has_aux=True)
    masks = jnp.asarray(out_masks(spec))
    outs = [
        fn(jax.tree.map(lambda x, l=l: x[l], params), u[:, l], a_tm1, y[:, l], masks[l]) for l in range(spec.num_cells)
    ]
    grads = jax.tree.map(lambda *g: jnp.stack(g), *[g for _, g in outs])
    loss = jnp.stack([lq[0] for lq, _ in outs])
    q_mean = jnp.stack([lq[1] for lq, _ in outs])
    return grads, loss, q_mean


def local_grads_unpadded(params, spec: NetSpec, u, a_tm1, y, loss_kind: str):
    """The same as :func:`local_grads`, one cell at a time at the cell's own
    widths (no padded rows or columns in the matmuls).

    Padding is inert (zero inputs, masked outputs, zero gradients), so this
    gives the same numbers; on a CPU, where a batched matmul over the layer
    axis is no faster than the same matmuls one after another, skipping the
    padding is the cheaper way (``layer_update=loop``; benchmarks).

    Returns per-cell *unpadded* gradients (a list of L dicts), loss [L], q_mean [L].
    """
    fn = jax.value_and_grad(partial(cell_loss, cell=spec.cell, loss_kind=loss_kind, mask_l=None), has_aux=True)
    outs = [fn(p_l, u[:, l, : spec.input_dim(l)], a_tm1, y[:, l]) for l, p_l in enumerate(cells_of(params, spec))]
    return [g for _, g in outs], jnp.stack([lq[0] for lq, _ in outs]), jnp.stack([lq[1] for lq, _ in outs])


def fused_grads(
    params, target_params, spec: NetSpec, batch: Transition, gamma, double_q: bool, mode: str, loss_kind: str
):
    """:func:`prepare` and the local gradients in one pass (``layer_update=fused``).

    ``prepare`` runs the online stack over s_t only to get every cell's input,
    and the gradient pass runs each cell forward again from that input. Here
    each cell's forward over s_t is ``jax.vjp``'d at the cell's own widths as
    the stack is walked, so the residuals of that one forward serve the
    gradient once the targets (which need all of h_t) are known: one forward
    of the stack fewer per update, same numbers.

    Returns per-cell *unpadded* gradients (a list of L dicts), loss [L], q_mean [L].
    """
    ctx = sampled_context(params, spec, batch, mode)
    x_t = batch.obs[:, -1].astype(jnp.float32)  # [B, D]
    a_tm1 = batch.action[:, -1]
    ctx_t, qs, vjps = fused_forward(params, spec, x_t, ctx)
    y = cell_targets(params, target_params, spec, ctx_t, batch, gamma, double_q)  # [B, L]
    return fused_backward(qs, vjps, a_tm1, y, loss_kind)


def fused_forward(params, spec: NetSpec, x_t, ctx: Context):
    """The stack over ``x_t [B, D]`` in context ``ctx``, each cell's forward ``jax.vjp``'d
    at its own widths: (h_t as a constant ``Context [B, L, W_max]``, per-cell Q
    ``[B, A]``, per-cell vjp functions) for :func:`fused_backward`."""
    below, hs, qs, vjps = x_t, [], [], []
    for l, (w, p_l) in enumerate(zip(spec.widths, cells_of(params, spec), strict=True)):
        u_l = jax.vmap(partial(cell_input, spec, l))(x_t, below, ctx.h)  # [B, D_in(l)], constants

        def fwd(p, u_l=u_l):
            h, q = cell_apply(p, u_l, spec.cell)
            return q, h  # h is aux: it feeds other cells only through stop_gradient

        q_l, vjp_l, h_l = jax.vjp(fwd, p_l, has_aux=True)
        hs.append(jnp.pad(h_l, ((0, 0), (0, spec.w_max - w))))
        qs.append(q_l)
        vjps.append(vjp_l)
        below = h_l
    return Context(h=jax.lax.stop_gradient(jnp.stack(hs, axis=1))), qs, vjps  # h: [B, L, W_max]


def fused_backward(qs, vjps, a_tm1, y, loss_kind: str):
    """Per-cell unpadded gradients, loss [L], q_mean [L] of :func:`fused_forward`'s
    cells towards targets ``y [B, L]``."""

    def loss_of_q(q_tm1, y_l):
        td = jax.vmap(losses.td_error)(q_tm1, a_tm1, y_l)
        return jnp.mean(losses.td_loss(td, loss_kind))

    grads, loss, q_mean = [], [], []
    for l in range(len(qs)):
        loss_l, dq_l = jax.value_and_grad(loss_of_q)(qs[l], y[:, l])
        grads.append(vjps[l](dq_l)[0])
        loss.append(loss_l)
        q_mean.append(jnp.mean(jnp.take_along_axis(qs[l], a_tm1[:, None], axis=1)[:, 0]))
    return grads, jnp.stack(loss), jnp.stack(q_mean)


def prepare(params, target_params, spec: NetSpec, batch: Transition, gamma: float, double_q: bool, mode: str):
    """Inputs and targets of every cell for a sampled batch: ``u [B,L,D_in]``, ``a [B]``, ``y [B,L]``."""
    ctx = sampled_context(params, spec, batch, mode)
    x_t = batch.obs[:, -1].astype(jnp.float32)
    out_t = jax.vmap(network_step, in_axes=(None, None, 0, 0))(params, spec, ctx, x_t)
    ctx_t = Context(h=jax.lax.stop_gradient(out_t.h))
    y = cell_targets(params, target_params, spec, ctx_t, batch, gamma, double_q)
    return jax.lax.stop_gradient(out_t.u), batch.action[:, -1], y


def fit_inputs(params, spec: NetSpec, obs, ctx: Context):
    """Every cell's input ``u [B, L, D_in_max]`` (a constant) for given targets
    (learner=pqn): the stack run with the *current* ``params`` over ``obs [B, D]``
    in the context ``ctx`` (``h [B, L, W_max]``) the sample was acted in, kept as
    it was. So h_t^{l-1} (from below) is fresh, h_{t-1} (from above and the own
    past) is the acting-time one."""
    out = jax.vmap(network_step, in_axes=(None, None, 0, 0))(params, spec, ctx, obs.astype(jnp.float32))
    return jax.lax.stop_gradient(out.u)


def network_losses_fixed_targets(params, spec: NetSpec, obs, ctx: Context, a, y, loss_kind: str):
    """Every cell's loss ``[L]`` towards given targets ``y [B, L]``, straight through
    the network (the reference for :func:`make_lf_agent`'s ``fit`` in tests)."""
    out = jax.vmap(network_step, in_axes=(None, None, 0, 0))(params, spec, ctx, obs.astype(jnp.float32))

    def one(q_l, y_l):
        td = jax.vmap(losses.td_error)(q_l, a, y_l)
        return jnp.mean(losses.td_loss(td, loss_kind))

    return jax.vmap(one, in_axes=(1, 1))(out.q, y)


def network_losses(
    params, target_params, spec: NetSpec, batch: Transition, gamma: float, double_q: bool, mode: str, loss_kind: str
):
    """Every cell's loss ``[L]`` computed straight through the network.

    The reference semantics for tests: its Jacobian w.r.t. ``params`` must be
    block diagonal (no error crosses cells) and its diagonal blocks must equal
    :func:`local_grads`.
    """
    ctx = sampled_context(params, spec, batch, mode)
    x_t = batch.obs[:, -1].astype(jnp.float32)
    out_t = jax.vmap(network_step, in_axes=(None, None, 0, 0))(params, spec, ctx, x_t)
    y = cell_targets(params, target_params, spec, Context(h=jax.lax.stop_gradient(out_t.h)), batch, gamma, double_q)
    a = batch.action[:, -1]

    def one(q_l, y_l):
        td = jax.vmap(losses.td_error)(q_l, a, y_l)
        return jnp.mean(losses.td_loss(td, loss_kind))

    return jax.vmap(one, in_axes=(1, 1))(out_t.q, y)


# ---------------------------------------------------------------------------
# The agent
# ---------------------------------------------------------------------------


def context_mode(cfg, spec: NetSpec) -> str:
    """How a sampled transition gets h_{t-1}: ``cfg.context``, or ``none`` where no cell reads it."""
    return cfg.context if spec.has_context else "none"


def layout_of(cfg) -> str:
    """The parameter layout an update needs (:mod:`lfjax.kernels.network`)."""
    return "stacked" if cfg.layer_update == "vmap" else "cells"


def make_lf_agent(cfg, obs_dim: int, num_actions: int) -> Agent:
    spec = net_spec(cfg, obs_dim, num_actions)
    opt = make_optimizer(cfg)
    # A net without a context (forward_connections=false recurrent=false) neither
    # stores one in the replay nor burns one in: its samples are single steps.
    mode = context_mode(cfg, spec)
    layout = layout_of(cfg)

    def act(params, ctx: Context, obs):
        out = network_step(params, spec, ctx, obs)
        return out.q, Context(h=out.h)

    def update_vmap(params, target_params, opt_state, batch: Transition, hyper=None):
        lr, gamma = (cfg.lr, cfg.gamma) if hyper is None else (hyper.lr, hyper.gamma)
        u, a, y = prepare(params, target_params, spec, batch, gamma, cfg.double_q, mode)
        grads, loss, q_mean = local_grads(params, spec, u, a, y, cfg.loss)
        params, opt_state = apply_stacked(params, opt_state, mean_over_shards(cfg, grads), lr)
        return params, opt_state, UpdateMetrics(loss=loss, q_mean=q_mean)

    def apply_stacked(params, opt_state, grads, lr):
        direction, opt_state = jax.vmap(opt.update)(grads, opt_state, params)
        return apply_updates(params, direction, lr), opt_state

    def cell_grads(params, target_params, batch, gamma):
        if cfg.layer_update == "fused":
            return fused_grads(params, target_params, spec, batch, gamma, cfg.double_q, mode, cfg.loss)
        u, a, y = prepare(params, target_params, spec, batch, gamma, cfg.double_q, mode)
        return local_grads_unpadded(params, spec, u, a, y, cfg.loss)

    # loop and fused: the parameters and the optimiser's state are per cell at
    # the cell's own shapes, so Adam reads and writes only real parameters, in place.
    def update_cells(params, target_params, opt_state, batch: Transition, hyper=None):
        lr, gamma = (cfg.lr, cfg.gamma) if hyper is None else (hyper.lr, hyper.gamma)
        grads, loss, q_mean = cell_grads(params, target_params, batch, gamma)
        # data shards: every cell's gradient in one all-reduce (each cell's stays its own)
        params, opt_state = apply_cells(params, opt_state, mean_over_shards(cfg, grads), lr)
        return params, opt_state, UpdateMetrics(loss=loss, q_mean=q_mean)

    def apply_cells(params, opt_state, grads, lr):
        new_params, new_state = [], []
        for g_l, s_l, p_l in zip(grads, opt_state, params, strict=True):
            d_l, s_l = opt.update(g_l, s_l, p_l)
            new_params.append(apply_updates(p_l, d_l, lr))
            new_state.append(s_l)
        return tuple(new_params), tuple(new_state)

    # learner=pqn: the same local losses and optimiser steps towards given targets
    # (Agent.fit); the cells' inputs from fit_inputs (fused: from fused_forward, the
    # same numbers with one forward of the stack fewer).
    def fit(params, opt_state, obs, ctx: Context, a, y, hyper=None):
        lr = cfg.lr if hyper is None else hyper.lr
        if layout == "stacked":
            grads, loss, q_mean = local_grads(params, spec, fit_inputs(params, spec, obs, ctx), a, y, cfg.loss)
            params, opt_state = apply_stacked(params, opt_state, mean_over_shards(cfg, grads), lr)
        else:
            if cfg.layer_update == "fused":
                _, qs, vjps = fused_forward(params, spec, obs.astype(jnp.float32), ctx)
                grads, loss, q_mean = fused_backward(qs, vjps, a, y, cfg.loss)
            else:
                u = fit_inputs(params, spec, obs, ctx)
                grads, loss, q_mean = local_grads_unpadded(params, spec, u, a, y, cfg.loss)
            params, opt_state = apply_cells(params, opt_state, mean_over_shards(cfg, grads), lr)
        return params, opt_state, UpdateMetrics(loss=loss, q_mean=q_mean)

    stacked = layout == "stacked"
    return Agent(
        name=cfg.agent,
        num_cells=spec.num_cells,
        num_actions=num_actions,
        init=lambda key: init_network(key, spec, layout),
        init_context=lambda: zero_context(spec),
        act=act,
        init_opt=jax.vmap(opt.init) if stacked else (lambda params: tuple(opt.init(p_l) for p_l in params)),
        update=update_vmap if stacked else update_cells,
        context_shape=(spec.num_cells, spec.w_max) if mode == "stored" else None,
        seq_len=cfg.context_len + 1 if mode == "burn_in" else 1,
        num_params=num_params(spec),
        fit=fit,
    )
