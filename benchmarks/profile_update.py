"""Where one compiled update's time goes, op by op (issue 15's profiler step).

``python -m benchmarks.profile_update [--agent lf] [--layers 256,128,128]
[--batch 32] [--layer-update fused] [--env breakout] [--matmul-dtype float32] [--top 25]``

Runs the update as the throughput benchmark times it (``n`` updates in one
``lax.scan``), under ``jax.profiler.trace``, and reads the trace back with
``jax.profiler.ProfileData``: XLA's CPU runtime records one event per executed
op (a thunk: a loop fusion, a library matmul or reduction, a copy). Printed:
the ops executed per update, their summed time per update, the time by kind of
op, and the costliest ops with the jax operation each came from (the HLO's
``op_name``). Compare two agents with two calls. The summed op time counts
both of XLA's threads, so it exceeds the wall time when ops overlap; on a
machine that runs other work it is inflated, but the op counts are exact.
"""

from __future__ import annotations

import argparse
import collections
import re
import tempfile
from pathlib import Path

import jax

from benchmarks.timing import fake_batch, updates_in_scan
from lfjax import envs
from lfjax.agents import make_agent
from lfjax.config import make_config

_RUNTIME = ("ThunkExecutor", "ThreadpoolListener", "end:")  # the runtime's own spans, not ops


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> the jax operation it came from (``op_name``)."""
    out = {}
    for m in re.finditer(r"%([\w.\-]+) = .*?op_name=\"([^\"]*)\"", hlo_text):
        out[m.group(1)] = m.group(2).replace("jit(many)/while/body/", "")
    return out


def op_shapes(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> its result shape, e.g. ``f32[256,3,256]{2,1,0}``."""
    return {m.group(1): m.group(2) for m in re.finditer(r"%([\w.\-]+) = (\S+) ", hlo_text)}


def kind_of(op: str) -> str:
    """``ynn_fusion.43`` -> ``ynn_fusion`` (a YNNPACK call: matmul or reduction)."""
    return re.sub(r"[.\d]+$", "", op)


def profile(cfg, env: str, n: int = 20, calls: int = 5) -> dict:
    spec = envs.make_env(env)
    agent = make_agent(cfg, spec)
    params = agent.init(jax.random.key(0))
    opt = agent.init_opt(params)
    many = updates_in_scan(agent, fake_batch(agent, spec, cfg.batch_size, agent.seq_len), n)
    jax.block_until_ready(many(params, opt))  # compiled outside the trace
    hlo = many.lower(params, opt).compile().as_text()
    names, shapes = op_names(hlo), op_shapes(hlo)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(calls):
                jax.block_until_ready(many(params, opt))
        pb = next(Path(d).rglob("*.xplane.pb"))
        data = jax.profiler.ProfileData.from_file(str(pb))
    ns, count = collections.Counter(), collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            if not line.name.startswith("tf_XLAEigen"):  # XLA's intra-op threads run the ops
                continue
            for ev in line.events:
                if ev.name.startswith(_RUNTIME):
                    continue
                ns[ev.name] += ev.duration_ns
                count[ev.name] += 1
    per = n * calls
    return dict(ns=ns, count=count, per=per, names=names, shapes=shapes, num_params=agent.num_params)


def report(res: dict, top: int) -> str:
    ns, count, per = res["ns"], res["count"], res["per"]
    kinds_ns, kinds_n = collections.Counter(), collections.Counter()
    for op, v in ns.items():
        # the kind of op, and the jax primitive it came from (a library call of
        # kind ynn_fusion may be a matmul or a reduction)
        k = f"{kind_of(op)} ({res['names'].get(op, '?').rsplit('/', 1)[-1]})"
        kinds_ns[k] += v
        kinds_n[k] += count[op]
    lines = [
        f"params {res['num_params']:,}: {sum(count.values()) / per:.0f} ops per update, "
        f"{sum(ns.values()) / per / 1e6:.3f} ms of op time per update (both threads)",
        "",
        "| kind | ops per update | ms per update |",
        "|---|---|---|",
    ]
    for k, v in kinds_ns.most_common():
        lines.append(f"| {k} | {kinds_n[k] / per:.1f} | {v / per / 1e6:.3f} |")
    lines += ["", "| op | shape | ms per update | from |", "|---|---|---|---|"]
    for op, v in ns.most_common(top):
        shape = res["shapes"].get(op, "")
        lines.append(f"| {op} | {shape} | {v / per / 1e6:.3f} | {res['names'].get(op, '')[:80]} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default="lf", choices=("lf", "ad", "dqn"))
    ap.add_argument("--layers", default="256,128,128")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--layer-update", default="fused", choices=("vmap", "loop", "fused"))
    ap.add_argument("--context", default="stored", choices=("stored", "burn_in"))
    ap.add_argument("--env", default="breakout")
    ap.add_argument("--matmul-dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args(argv)
    layers = tuple(int(w) for w in args.layers.split(","))
    extra = {} if args.agent == "dqn" else dict(layer_update=args.layer_update, context=args.context)
    cfg = make_config(agent=args.agent, layers=layers, batch_size=args.batch, matmul_dtype=args.matmul_dtype, **extra)
    print(report(profile(cfg, args.env), args.top))


if __name__ == "__main__":
    main()
