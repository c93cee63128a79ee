"""The cells' optimiser step as lfjax runs it (optax) against one hand-fused expression.

    python -m benchmarks.optimizer_ab [--agent ad] [--env asterix] [--layers 64,48,48] [--steps 200] [--rounds 4]

Issue 15 asks whether one optimiser step over all cells' parameters at once
would be faster than optax's chain per cell. The step is elementwise and
reads and writes every parameter, gradient and moment, so it is bound by
memory traffic, not by the op count: this times the per-cell
(``clip_by_global_norm`` where the preset clips) + ``scale_by_adam`` + ``params - lr * d`` of the cpu
preset (:func:`lfjax.agents.base.make_optimizer`) against the same
arithmetic written as one expression per leaf (one read of g, m, v, p and one
write of m, v, p, the least traffic any layout could have), each ``--steps``
steps in a jitted ``lax.scan`` on the preset's real parameter tree, in
interleaved rounds. Prints one JSON line: the median ms per step of each,
and the largest difference of the parameters after the steps.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import optax

from benchmarks.timing import interleaved_medians
from lfjax import envs
from lfjax.agents.base import make_optimizer
from lfjax.agents.lf import net_spec
from lfjax.config import make_config
from lfjax.kernels.network import init_network

LR = 3e-4


def optax_step(opt):
    def step(params, states, grads):
        new_p, new_s = [], []
        for p, s, g in zip(params, states, grads, strict=True):
            d, s = opt.update(g, s, p)
            new_p.append(jax.tree.map(lambda a, b: a + (-LR) * b, p, d))
            new_s.append(s)
        return tuple(new_p), tuple(new_s)

    return step


def fused_step(cfg):
    b1, b2, eps, clip = cfg.adam_b1, cfg.adam_b2, cfg.adam_eps, cfg.max_grad_norm

    def step(params, states, grads):
        new_p, new_s = [], []
        for p, state, g in zip(params, states, grads, strict=True):
            adam = state[-1]  # (clip's empty state, adam's) or (adam's,)
            norm = optax.tree.norm(g)
            scale = jnp.where(norm < clip, 1.0, clip / norm) if clip > 0 else 1.0
            count = optax.safe_increment(adam.count)
            c1, c2 = 1 - b1**count, 1 - b2**count

            def one(p, g, m, v, scale=scale, c1=c1, c2=c2):
                g = g * scale
                m = b1 * m + (1 - b1) * g
                v = b2 * v + (1 - b2) * g * g
                return p + (-LR) * ((m / c1) / (jnp.sqrt(v / c2) + eps)), m, v

            out = jax.tree.map(one, p, g, adam.mu, adam.nu)
            pick = [jax.tree.map(lambda t, i=i: t[i], out, is_leaf=lambda x: isinstance(x, tuple)) for i in range(3)]
            new_p.append(pick[0])
            new_s.append((*state[:-1], adam._replace(count=count, mu=pick[1], nu=pick[2])))
        return tuple(new_p), tuple(new_s)

    return step


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agent", default="ad", choices=("lf", "ad"))
    ap.add_argument("--env", default="asterix")
    ap.add_argument("--layers", default="")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=4)
    a = ap.parse_args(argv)
    over = dict(env=a.env, agent=a.agent, preset="cpu", layer_update="loop")
    if a.layers:
        over["layers"] = tuple(int(w) for w in a.layers.split(","))
    cfg = make_config(over)
    if cfg.optimizer != "adam":
        raise SystemExit(f"error: {a.agent}'s cpu preset uses {cfg.optimizer}; this times adam (clipped or not)")
    env = envs.make_env(cfg.env, cfg.sticky_prob, cfg.max_episode_steps)
    spec = net_spec(cfg, env.obs_dim, env.num_actions)
    params = init_network(jax.random.key(0), spec, "cells")
    opt = make_optimizer(cfg)
    states = tuple(opt.init(p) for p in params)
    grads = jax.tree.map(lambda x: 0.01 * jax.random.normal(jax.random.key(1), x.shape), params)

    def scanned(step):
        def body(c, _):
            return step(*c, grads), None

        return jax.jit(lambda p, s: jax.lax.scan(body, (p, s), None, length=a.steps)[0])

    fns = {"optax": scanned(optax_step(opt)), "fused": scanned(fused_step(cfg))}
    ends = {k: jax.block_until_ready(f(params, states)) for k, f in fns.items()}  # compiled
    diff = max(
        float(jnp.max(jnp.abs(x - y)))
        for x, y in zip(jax.tree.leaves(ends["optax"][0]), jax.tree.leaves(ends["fused"][0]), strict=True)
    )
    calls = {k: lambda f=f: jax.block_until_ready(f(params, states)) for k, f in fns.items()}
    med = {k: s / a.steps * 1e3 for k, s in interleaved_medians(calls, a.rounds).items()}
    out = dict(
        agent=a.agent,
        env=a.env,
        layers=list(cfg.layers),
        params=int(sum(x.size for x in jax.tree.leaves(params))),
        ms_per_step=med,
        fused_over_optax=med["fused"] / med["optax"],
        max_param_diff=diff,
    )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
