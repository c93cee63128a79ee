"""Burn-in's share of an update, and burn-in with the observation's products taken out of its loop.

    python -m benchmarks.burn_in_ab [--agent ad] [--env asterix] [--batch 128] [--rounds 5] [--reps 20]

``context=burn_in`` runs the stack over the ``context_len`` steps before every sampled
one (:func:`lfjax.kernels.network.burn_in`, a ``lax.scan`` of ``network_step``): per step
and cell one product of the cell's whole input. The observation's part of those inputs
(cell 0's, and with AD's input skip every cell's) does not depend on the scan's carry,
so all K steps of it can be one ``[B*K, D] x [D, sum W]`` product before the loop,
leaving the loop the products of the context blocks (``hoisted`` below: the same
function to float rounding, checked here). This times, at the cpu preset's shapes, in
interleaved rounds of ``--reps`` calls in one program each: the preset's whole update
with burn-in, ``burn_in`` as lfjax runs it, and the hoisted form. One JSON line: the
median milliseconds of each, burn-in's share of the update, and burn-in / hoisted.

The hoisted form is not lfjax's: measured 1.11x on AD's burn-in (1.23x in another
sitting) and 1.03x on LF's at the cpu preset, 2-4% of an update (2026-12-24, 38th
session; ``benchmarks/results/2026-12-24-dropped/burn-in-ab.jsonl``): the loop's 30 small
cell steps (products, LayerNorm, the episode-start resets) are what burn-in costs, not its MACs.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import interleaved_medians, updates_in_scan
from lfjax.agents import make_agent
from lfjax.agents.lf import net_spec
from lfjax.config import make_config
from lfjax.envs import make_env
from lfjax.kernels.cells import layer_norm
from lfjax.kernels.network import NetSpec, burn_in, cells_of
from lfjax.kernels.replay import Transition


def _split_rows(p: dict, spec: NetSpec, l: int):
    """Cell ``l``'s ``w_in`` rows as (the observation's ``[D, W]`` or None, [(block, rows)] of the rest)."""
    x_rows, rest, off = None, [], 0
    for name, n in spec.input_parts(l):
        rows = p["w_in"][off : off + n]
        if name == "x" or (name == "below" and l == 0):
            x_rows = rows
        else:
            rest.append((name, rows))
        off += n
    return x_rows, rest


def hoisted(params, spec: NetSpec, x_seq: jax.Array, is_first: jax.Array) -> jax.Array:
    """:func:`lfjax.kernels.network.burn_in` over a batch, ``x_seq [B, K, D]``, ``is_first
    [B, K]`` -> h ``[B, L, W_max]``, the observation's products of all K steps before the loop."""
    cells = cells_of(params, spec)
    split = [_split_rows(p, spec, l) for l, p in enumerate(cells)]
    reads_x = [l for l, (xr, _) in enumerate(split) if xr is not None]  # LF: cell 0; AD: every cell
    wx = jnp.concatenate([split[l][0] for l in reads_x], axis=1)
    xw = jnp.einsum("bkd,dw->kbw", x_seq, wx)  # [K, B, sum of their W]
    cuts = np.cumsum([spec.widths[l] for l in reads_x])[:-1]

    def step(h, inp):  # h [B, L, W_max]: h_{t-1}
        xw_t, first = inp
        h = jnp.where(first[:, None, None], 0.0, h)
        pre = dict(zip(reads_x, jnp.split(xw_t, cuts, axis=1), strict=True))
        below, hs = None, []
        for l, (p, (_, rest)) in enumerate(zip(cells, split, strict=True)):
            w = spec.widths[l]
            z = pre[l] + p["b_in"] if l in pre else p["b_in"]
            for name, rows in rest:
                src = below if name == "below" else h[:, l + 1 if name == "above_tm1" else l]
                z = z + src[:, : rows.shape[0]] @ rows
            h_l = jax.nn.relu(z)
            if spec.cell.layer_norm:
                h_l = layer_norm(h_l, jnp.ones((w,), h_l.dtype), p["ln_scale"], p["ln_bias"])
            hs.append(jnp.pad(h_l, ((0, 0), (0, spec.w_max - w))))
            below = h_l
        return jnp.stack(hs, axis=1), None

    h0 = jnp.zeros((x_seq.shape[0], spec.num_cells, spec.w_max), x_seq.dtype)
    return jax.lax.scan(step, h0, (xw, is_first.T))[0]


def lfjax_burn_in(params, spec: NetSpec, x_seq, is_first):
    return jax.vmap(burn_in, in_axes=(None, None, 0, 0))(params, spec, x_seq, is_first).h


def setup(agent: str, env_name: str, batch: int):
    cfg = make_config(dict(env=env_name, agent=agent, preset="cpu", context="burn_in", batch_size=batch))
    env = make_env(env_name, cfg.sticky_prob)
    ag = make_agent(cfg, env)
    spec = net_spec(cfg, env.obs_dim, env.num_actions)
    ks = jax.random.split(jax.random.key(0), 4)
    params = ag.init(ks[0])
    s = cfg.context_len + 1
    obs = jax.random.bernoulli(ks[1], 0.1, (batch, s, env.obs_dim)).astype(jnp.uint8)
    first = jax.random.bernoulli(ks[2], 0.05, (batch, s))
    batch_t = Transition(
        obs=obs,
        action=jax.random.randint(ks[3], (batch, s), 0, env.num_actions),
        reward=jnp.zeros((batch, s)),
        terminated=jnp.zeros((batch, s), bool),
        next_obs=obs,
        is_first=first,
        context=None,
    )
    return cfg, ag, spec, params, batch_t


def programs(ag, spec, params, batch_t, reps: int) -> dict:
    """Each form as a program of ``reps`` calls whose every output is consumed (none is pruned,
    and no call is the same as the one before: the inputs move with the carry)."""
    x = batch_t.obs[:, :-1].astype(jnp.float32)
    first = batch_t.is_first[:, :-1]

    def scan_of(fn):
        @jax.jit
        def run(params, x):
            def body(c, _):
                return c + 1e-30 * jnp.sum(fn(params, spec, x + c, first)), None

            return jax.lax.scan(body, jnp.zeros(()), None, length=reps)[0]

        return lambda: jax.block_until_ready(run(params, x))

    opt = ag.init_opt(params)
    updates = updates_in_scan(ag, batch_t, reps)
    out = {"update": lambda: jax.block_until_ready(updates(params, opt))}
    out["burn_in"] = scan_of(lfjax_burn_in)
    out["hoisted"] = scan_of(hoisted)
    for f in out.values():
        f()  # compile
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", default="ad")
    ap.add_argument("--env", default="asterix")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=20)
    a = ap.parse_args(argv)
    cfg, ag, spec, params, batch_t = setup(a.agent, a.env, a.batch)
    x, first = batch_t.obs[:, :-1].astype(jnp.float32), batch_t.is_first[:, :-1]
    ref = jax.jit(lambda p: lfjax_burn_in(p, spec, x, first))(params)
    err = float(jnp.max(jnp.abs(jax.jit(lambda p: hoisted(p, spec, x, first))(params) - ref)))
    timed = interleaved_medians(programs(ag, spec, params, batch_t, a.reps), a.rounds)
    med = {k: s / a.reps * 1e3 for k, s in timed.items()}
    print(
        json.dumps(
            dict(
                agent=a.agent,
                env=a.env,
                layers=list(cfg.layers),
                batch=a.batch,
                context_len=cfg.context_len,
                max_abs_diff=err,
                update_ms=med["update"],
                burn_in_ms=med["burn_in"],
                hoisted_ms=med["hoisted"],
                burn_in_share=med["burn_in"] / med["update"],
                speedup=med["burn_in"] / med["hoisted"],
            )
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
