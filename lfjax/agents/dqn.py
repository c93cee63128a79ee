"""Backprop baselines in the same harness: an MLP DQN and the MinAtar paper's DQN."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp

from lfjax.agents.base import Agent, UpdateMetrics, apply_updates, count_params, make_optimizer, mean_over_shards
from lfjax.errors import ConfigError
from lfjax.kernels import losses
from lfjax.kernels.cells import layer_norm
from lfjax.kernels.dense import dense, dense_dot_general
from lfjax.kernels.replay import Transition

# The MLP's dot: plain. lfjax's dense kernel (lfjax.kernels.dense, which LF's cells and
# the MinAtar net use) made this update slower: at the cpu preset's matched size
# ([254, 127, 127], batch 128) 1.44 / 1.25 ms per update against 1.25 / 1.15 plain, and
# at the paper's ([985, 492, 492], batch 32) 3.30 / 3.34 against 3.41 / 3.15 (two
# interleaved sittings, 2026-12-15; `python -m benchmarks.dense_ab`, which swaps this).
# With matmul_dtype=bfloat16 the MLP takes the kernel, which is where the rounding is.
MLP_DOT = jax.lax.dot_general


class LayerNorm(nn.Module):
    """``nn.LayerNorm(epsilon=1e-6)``'s parameters (names, shapes, initial values) and
    function, to float rounding, through the cells' kernel (lfjax.kernels.cells.layer_norm):
    so that the matched DQN's LayerNorm runs as fast as the LF cell's, and the
    comparison is of the learning rule, not of two LayerNorms."""

    @nn.compact
    def __call__(self, x):
        w = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones_init(), (w,))
        bias = self.param("bias", nn.initializers.zeros_init(), (w,))
        return layer_norm(x, jnp.ones((w,), x.dtype), scale, bias)


class MLP(nn.Module):
    widths: Sequence[int]
    num_actions: int
    layer_norm: bool = False  # LayerNorm after every hidden relu, as the LF/AD cell's switch does
    matmul_dtype: str = "float32"  # lfjax.kernels.dense.OPERAND_DTYPES

    @nn.compact
    def __call__(self, x):
        dot = MLP_DOT if self.matmul_dtype == "float32" else partial(dense_dot_general, operands=self.matmul_dtype)
        for w in self.widths:
            x = nn.relu(nn.Dense(w, dot_general=dot)(x))
            if self.layer_norm:
                x = LayerNorm()(x)
        return nn.Dense(self.num_actions, dot_general=dot)(x)


class PatchConv3x3(nn.Module):
    """``nn.Conv(features, (3, 3), padding="VALID")`` as one matmul over 3x3 patches.

    Same parameters (names, shapes, initialisation) and the same function as
    flax's conv, to float rounding (``tests/test_agents.py``). Why: on XLA CPU
    the MinAtar net's conv and its gradients at batch 32 ran 2.3x slower than
    this (DQN update 675 vs 1,557 updates/s, one run side by side).
    """

    features: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):  # [..., H, W, C] -> [..., H-2, W-2, features]
        c = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, c, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        h, w = x.shape[-3] - 2, x.shape[-2] - 2
        # (i, j, c) order of the concatenated patch = the kernel's row-major order
        patches = jnp.concatenate([x[..., i : i + h, j : j + w, :] for i in range(3) for j in range(3)], axis=-1)
        return dense(patches, kernel.reshape(9 * c, self.features), self.matmul_dtype) + bias


class MinAtarQNet(nn.Module):
    """Young & Tian (2019): conv 16x3x3 stride 1 (valid), dense 128, linear out."""

    obs_shape: tuple[int, ...]
    num_actions: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        dot = partial(dense_dot_general, operands=self.matmul_dtype)
        x = x.reshape(x.shape[:-1] + tuple(self.obs_shape))
        x = nn.relu(PatchConv3x3(16, matmul_dtype=self.matmul_dtype, name="Conv_0")(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        x = nn.relu(nn.Dense(128, dot_general=dot)(x))
        return nn.Dense(self.num_actions, dot_general=dot)(x)


def mlp_num_params(obs_dim: int, widths: Sequence[int], num_actions: int) -> int:
    dims = [obs_dim, *widths, num_actions]
    return sum(a * b + b for a, b in zip(dims[:-1], dims[1:], strict=True))


def matched_widths(target: int, obs_dim: int, num_actions: int, shape: Sequence[int]) -> tuple[int, ...]:
    """Scale ``shape`` so the MLP has about ``target`` parameters."""
    lo, hi = 1e-3, 100.0
    for _ in range(60):
        s = (lo * hi) ** 0.5
        widths = tuple(max(1, round(s * w)) for w in shape)
        if mlp_num_params(obs_dim, widths, num_actions) < target:
            lo = s
        else:
            hi = s
    cands = [tuple(max(1, round(f * w)) for w in shape) for f in (lo, hi)]
    return min(cands, key=lambda ws: abs(mlp_num_params(obs_dim, ws, num_actions) - target))


def make_dqn_agent(cfg, obs_dim: int, obs_shape: tuple[int, ...], num_actions: int, lf_params: int) -> Agent:
    if cfg.agent == "dqn_minatar":
        if len(obs_shape) != 3:
            raise ConfigError(
                f"agent=dqn_minatar needs an image observation (MinAtar); env={cfg.env} has shape {obs_shape}"
            )
        net = MinAtarQNet(obs_shape=tuple(obs_shape), num_actions=num_actions, matmul_dtype=cfg.matmul_dtype)
    else:
        widths = cfg.dqn_layers or matched_widths(lf_params, obs_dim, num_actions, cfg.layers)
        net = MLP(tuple(widths), num_actions, layer_norm=cfg.layer_norm, matmul_dtype=cfg.matmul_dtype)
    opt = make_optimizer(cfg)

    def init(key):
        return net.init(key, jnp.zeros((obs_dim,), jnp.float32))

    def act(params, ctx, obs):
        return net.apply(params, obs)[None], ctx

    def update(params, target_params, opt_state, batch: Transition, hyper=None):
        lr, gamma = (cfg.lr, cfg.gamma) if hyper is None else (hyper.lr, hyper.gamma)
        x_tm1 = batch.obs[:, -1].astype(jnp.float32)
        x_t = batch.next_obs[:, -1].astype(jnp.float32)
        a_tm1 = batch.action[:, -1]
        r_t = batch.reward[:, -1]
        discount_t = losses.discount(gamma, batch.terminated[:, -1])
        q_t_value = net.apply(target_params, x_t)
        if cfg.double_q:
            y = jax.vmap(losses.double_q_target)(r_t, discount_t, q_t_value, net.apply(params, x_t))
        else:
            y = jax.vmap(losses.q_learning_target)(r_t, discount_t, q_t_value)
        return step(params, opt_state, x_tm1, a_tm1, y, lr)

    def step(params, opt_state, x_tm1, a_tm1, y, lr):
        """One backprop step of the whole net towards targets ``y [B]``."""

        def loss_fn(p):
            q_tm1 = net.apply(p, x_tm1)
            td = jax.vmap(losses.td_error)(q_tm1, a_tm1, y)
            q_taken = jnp.take_along_axis(q_tm1, a_tm1[:, None], axis=1)[:, 0]
            return jnp.mean(losses.td_loss(td, cfg.loss)), jnp.mean(q_taken)

        (loss, q_mean), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        direction, opt_state = opt.update(mean_over_shards(cfg, grads), opt_state, params)
        params = apply_updates(params, direction, lr)
        return params, opt_state, UpdateMetrics(loss=loss[None], q_mean=q_mean[None])

    def fit(params, opt_state, obs, ctx, a, y, hyper=None):
        """learner=pqn: towards given targets ``y [B, 1]`` (one head)."""
        lr = cfg.lr if hyper is None else hyper.lr
        return step(params, opt_state, obs.astype(jnp.float32), a, y[:, 0], lr)

    n = count_params(jax.eval_shape(init, jax.random.key(0)))
    return Agent(
        name=cfg.agent,
        num_cells=1,
        num_actions=num_actions,
        init=init,
        init_context=lambda: (),
        act=act,
        init_opt=opt.init,
        update=update,
        context_shape=None,
        seq_len=1,
        num_params=n,
        fit=fit,
    )
