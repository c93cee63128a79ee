"""Where an LF update's time goes, side by side with the matched DQN update.

    python -m benchmarks.components [--agent lf|ad] [--layers 256,128,128] [--batch 256]

Times (compiled, median of repeats, ms; whole updates per update, timed ten
at a time inside a ``lax.scan`` as in training): one network forward over the batch,
``prepare`` (the forwards that give every cell's input and target), the
cells' local gradients vmapped over the padded layer axis, the same cell by
cell at their own widths, ``fused_grads`` (the forward that gives the targets'
context also gives the gradients), and the whole update each way
(``layer_update=vmap|loop|fused``), next to DQN's.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp

from benchmarks.timing import fake_batch, timeit, updates_in_scan
from lfjax import envs
from lfjax.agents import lf, make_agent
from lfjax.agents.dqn import matched_widths
from lfjax.config import make_config
from lfjax.kernels.network import network_step

SCAN = 10  # whole updates are timed SCAN at a time inside a scan, as in training


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", default="lf", choices=("lf", "ad"))
    ap.add_argument("--layers", default="256,128,128")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args(argv)
    layers = tuple(int(w) for w in args.layers.split(","))
    spec = envs.make_env("breakout")
    cfg = make_config(agent=args.agent, layers=layers, batch_size=args.batch)
    agent = make_agent(cfg, spec)
    loop_agent, vmap_agent, fused_agent = (
        make_agent(make_config(agent=args.agent, layers=layers, batch_size=args.batch, layer_update=lu), spec)
        for lu in ("loop", "vmap", "fused")
    )
    # matched to this agent's parameter count (an AD cell has ~5x an LF cell's at the same width)
    dqn_widths = matched_widths(agent.num_params, spec.obs_dim, spec.num_actions, layers)
    dqn = make_agent(make_config(layers=layers, dqn_layers=dqn_widths, batch_size=args.batch, agent="dqn"), spec)
    ns = lf.net_spec(cfg, spec.obs_dim, spec.num_actions)
    p = vmap_agent.init(jax.random.key(0))  # the stacked layout (vmap)
    o = vmap_agent.init_opt(p)
    pc = fused_agent.init(jax.random.key(0))  # per cell (loop and fused): the same values
    fo = fused_agent.init_opt(pc)
    b = fake_batch(agent, spec, args.batch, 1)
    ctx = lf.sampled_context(p, ns, b, "stored")
    x = b.obs[:, -1].astype(jnp.float32)
    u, a, y = jax.jit(lambda p: lf.prepare(p, p, ns, b, 0.99, True, "stored"))(p)
    pd = dqn.init(jax.random.key(0))
    od = dqn.init_opt(pd)
    fns = {
        "lf network forward": (jax.jit(lambda p: jax.vmap(network_step, (None, None, 0, 0))(p, ns, ctx, x).q), (p,)),
        "lf prepare (3 forwards)": (jax.jit(lambda p: lf.prepare(p, p, ns, b, 0.99, True, "stored")), (p,)),
        "lf local grads, vmap (padded)": (jax.jit(lambda p: lf.local_grads(p, ns, u, a, y, "mse")), (p,)),
        "lf local grads, loop (own widths)": (jax.jit(lambda p: lf.local_grads_unpadded(p, ns, u, a, y, "mse")), (pc,)),
        "lf update, layer_update=vmap": (updates_in_scan(vmap_agent, b, SCAN), (p, o)),
        "lf update, layer_update=loop": (updates_in_scan(loop_agent, b, SCAN), (pc, fo)),
        "lf fused grads (prepare + grads)": (
            jax.jit(lambda p: lf.fused_grads(p, p, ns, b, 0.99, True, "stored", "mse")),
            (pc,),
        ),
        "lf update, layer_update=fused": (updates_in_scan(fused_agent, b, SCAN), (pc, fo)),
        "dqn update (matched)": (updates_in_scan(dqn, b, SCAN), (pd, od)),
    }
    res = dict(
        agent=args.agent,
        layers=list(layers),
        batch=args.batch,
        lf_params=agent.num_params,
        dqn_params=dqn.num_params,
        ms={},
    )
    for name, (f, fargs) in fns.items():
        per_call = SCAN if " update" in name else 1
        res["ms"][name] = timeit(f, *fargs, repeats=args.repeats, inner=5)[2] * 1e3 / per_call
        print(f"{name:36s} {res['ms'][name]:8.2f} ms", flush=True)
    d = res["ms"]["dqn update (matched)"]
    for k in ("vmap", "loop", "fused"):
        res[f"lf_over_dqn_speed_{k}"] = d / res["ms"][f"lf update, layer_update={k}"]
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
