"""Parameter and multiply-add accounting for any agent and env.

MACs are *model* multiply-adds: the matrix products the algorithm needs per
sample, counted on the unpadded shapes (the padded vmap layout may execute
more; the benchmarks compare against XLA's own count). Elementwise work is
not counted. The weight gradient of a dense layer costs as many MACs as its
forward product, the input gradient as many again.
"""

from __future__ import annotations

from typing import NamedTuple

from lfjax.agents import lf as lf_agent
from lfjax.agents.dqn import matched_widths
from lfjax.kernels.network import NetSpec


class Accounting(NamedTuple):
    num_params: int
    forward_macs: int  # one forward pass of one sample (all cells)
    update_macs: int  # one gradient update of one batch (learner=pqn: one minibatch)
    detail: dict


def _cell_macs(spec: NetSpec, l: int) -> tuple[int, int]:
    """(MACs of the cell's W_in product, MACs of its Q head) for one sample."""
    n_in, w, a = spec.input_dim(l), spec.widths[l], spec.cell.num_actions
    w_in = n_in * w
    if spec.cell.attention == "lf":
        head = a * w * w + a * w  # W_q^a h for every a, then <w_a, h>
    else:
        hh = spec.cell.num_heads
        head = n_in * hh * w + n_in * hh * a + hh * a * w + a * w  # z1, z2, z2^T z1, W h
    return w_in, head


def _batch(cfg) -> int:
    """Samples per update: the replay batch, or learner=pqn's minibatch."""
    if cfg.learner == "pqn":
        return cfg.rollout_steps * cfg.num_envs // cfg.num_minibatches
    return cfg.batch_size


def lf_accounting(cfg, obs_dim: int, num_actions: int) -> Accounting:
    spec = lf_agent.net_spec(cfg, obs_dim, num_actions)
    per_cell = [_cell_macs(spec, l) for l in range(spec.num_cells)]
    fwd = sum(a + b for a, b in per_cell)
    # s_t pass for the cells' inputs (no Q needed: counted without heads),
    # target pass at s_{t+1} (+ online pass with double Q), then per cell:
    # the local forward and its weight gradients (no input gradients).
    inputs_pass = sum(a for a, _ in per_cell)
    burn = cfg.context_len * inputs_pass if lf_agent.context_mode(cfg, spec) == "burn_in" else 0
    per_sample = burn + inputs_pass + fwd * (2 if cfg.double_q else 1) + 2 * fwd
    if cfg.learner == "pqn":  # targets come from the rollout's own forward (not counted here)
        burn, per_sample = 0, inputs_pass + 2 * fwd
    return Accounting(
        num_params=lf_agent.num_params(spec),
        forward_macs=fwd,
        update_macs=per_sample * _batch(cfg),
        detail=dict(per_cell_macs=[a + b for a, b in per_cell], burn_in_macs=burn),
    )


def _mlp_macs(dims: list[int]) -> list[int]:
    return [a * b for a, b in zip(dims[:-1], dims[1:], strict=True)]


def dqn_accounting(cfg, obs_dim: int, obs_shape: tuple[int, ...], num_actions: int) -> Accounting:
    if cfg.agent == "dqn_minatar":
        h, w, c = obs_shape
        conv = (h - 2) * (w - 2) * 16 * 9 * c
        dense = _mlp_macs([(h - 2) * (w - 2) * 16, 128, num_actions])
        layers = [conv, *dense]
        params = 9 * c * 16 + 16 + sum(dense) + 128 + num_actions
    else:
        lf_params = lf_agent.num_params(lf_agent.net_spec(cfg, obs_dim, num_actions))
        widths = cfg.dqn_layers or matched_widths(lf_params, obs_dim, num_actions, cfg.layers)
        dims = [obs_dim, *widths, num_actions]
        layers = _mlp_macs(dims)
        params = sum(layers) + sum(dims[1:])
    fwd = sum(layers)
    # target pass (+ online pass with double Q), forward, weight gradients of
    # every layer, input gradients of every layer but the first.
    target = 0 if cfg.learner == "pqn" else fwd * (2 if cfg.double_q else 1)  # pqn: targets from the rollout
    per_sample = target + fwd + fwd + (fwd - layers[0])
    return Accounting(num_params=params, forward_macs=fwd, update_macs=per_sample * _batch(cfg), detail={})


def accounting(cfg, env_spec) -> Accounting:
    if cfg.agent in ("lf", "ad"):
        return lf_accounting(cfg, env_spec.obs_dim, env_spec.num_actions)
    return dqn_accounting(cfg, env_spec.obs_dim, env_spec.obs_shape, env_spec.num_actions)
