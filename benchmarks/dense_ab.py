"""The matched MLP DQN's update with lfjax's dense kernel against plain ``nn.Dense``.

    python -m benchmarks.dense_ab [--layers 128,64,64] [--batch 128] [--rounds 7]

``lfjax.kernels.dense`` moves the weight gradient onto XLA CPU's fast matmul
path; it was measured on LF's update. This asks whether the MLP DQN would
gain or lose by it at a given size (it measured slower, so the MLP traces
``dqn.MLP_DOT = lax.dot_general``): both variants compiled in one process
(the kernel's by tracing the MLP with ``dense_dot_general``), then
timed in interleaved rounds of 10 updates in a ``lax.scan``, as in training.
Prints one JSON line: median ms per update of each, and plain / dense.
"""

from __future__ import annotations

import argparse
import json

import jax

from benchmarks.timing import fake_batch, interleaved_medians, updates_in_scan
from lfjax import envs
from lfjax.agents import dqn, make_agent
from lfjax.config import make_config
from lfjax.kernels.dense import dense_dot_general

SCAN = 10


def compiled(cfg, spec, plain: bool):
    kept = dqn.MLP_DOT
    dqn.MLP_DOT = jax.lax.dot_general if plain else dense_dot_general
    try:
        agent = make_agent(cfg, spec)
        p = agent.init(jax.random.key(0))
        o = agent.init_opt(p)
        fn = updates_in_scan(agent, fake_batch(agent, spec, cfg.batch_size, 1), SCAN)
        jax.block_until_ready(fn(p, o))  # traced and compiled under the chosen dot
    finally:
        dqn.MLP_DOT = kept
    return fn, p, o


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--layers", default="128,64,64")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=7)
    a = ap.parse_args(argv)
    spec = envs.make_env("breakout")
    layers = tuple(int(w) for w in a.layers.split(","))
    lf = make_agent(make_config(agent="lf", layers=layers, batch_size=a.batch), spec)
    widths = dqn.matched_widths(lf.num_params, spec.obs_dim, spec.num_actions, layers)
    cfg = make_config(agent="dqn", layers=layers, dqn_layers=widths, batch_size=a.batch)
    variants = {"dense": compiled(cfg, spec, False), "plain": compiled(cfg, spec, True)}
    calls = {k: lambda fn=fn, p=p, o=o: jax.block_until_ready(fn(p, o)) for k, (fn, p, o) in variants.items()}
    med = {k: s * 1e3 / SCAN for k, s in interleaved_medians(calls, a.rounds).items()}
    out = dict(layers=list(layers), dqn_widths=list(widths), batch=a.batch, ms_per_update=med)
    out["plain_over_dense_time"] = med["plain"] / med["dense"]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
