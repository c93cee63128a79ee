"""Would bfloat16 matmuls make the cells faster on this CPU?

    python -m benchmarks.matmul_dtype [--shapes 1024x1024x1024,128x1112x512] [--rounds 5]
        [--train breakout:ad:pqn,breakout:lf:pqn,breakout:lf:replay,breakout:dqn:pqn] [--out FILE]

A lever for the throughput issue that changes the arithmetic, so it is worth a
learning-curve check only if XLA CPU runs bfloat16 products faster at all. Each
shape ``MxKxN`` is one jitted ``[M, K] @ [K, N]`` in four variants: float32;
bfloat16 operands with a float32 result (``preferred_element_type``); bfloat16
throughout; and lfjax's kernel with ``bfloat16`` on float32 operands, which
it converts inside the program, as ``matmul_dtype=bfloat16`` runs. The default
shapes are the matmul peak's and the largest product of an AD cell on Seaquest
at learner=pqn's minibatch: 128 samples of the bottom cell's 1,112 inputs
(1,000 of the frame, 112 of context) against its 8 heads x 64 units of
``w_z1``. Rounds call every variant once each, in an order that alternates;
prints one JSON line of the median GFLOP/s of each (model FLOPs, 2MKN).

``--train ENV:AGENT:LEARNER,...`` adds whole training, as in
:mod:`benchmarks.pqn`: each run's train chunks (one seed, one device, its
learner's settings at the cpu preset) with ``matmul_dtype=float32`` and
``bfloat16``, every row one chunk per round, compile and warm-up apart; env
steps/s, the median of the rounds, and bfloat16 / float32. Nothing else
should run while it does.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import bench_train_rounds, timeit
from lfjax.config import make_config
from lfjax.kernels.dense import matmul

VARIANTS = ("float32", "bf16_in_f32_out", "bfloat16", "kernel_bfloat16")


def product(variant: str):
    if variant == "bf16_in_f32_out":
        return jax.jit(lambda a, b: jnp.matmul(a, b, preferred_element_type=jnp.float32))
    if variant == "kernel_bfloat16":  # float32 operands converted inside, as matmul_dtype=bfloat16 runs
        return jax.jit(lambda a, b: matmul(a, b, "bfloat16"))
    return jax.jit(jnp.matmul)


def operands(m: int, k: int, n: int, variant: str):
    ka, kb = jax.random.split(jax.random.key(0))
    dtype = jnp.float32 if variant in ("float32", "kernel_bfloat16") else jnp.bfloat16
    return jax.random.normal(ka, (m, k), jnp.float32).astype(dtype), jax.random.normal(kb, (k, n)).astype(dtype)


def parse_shape(text: str) -> tuple[int, int, int]:
    try:
        m, k, n = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"error: shape {text!r} is not MxKxN (three integers, e.g. 128x1112x512)") from None
    return m, k, n


def measure(shapes, rounds: int) -> dict:
    rows = {}
    for m, k, n in shapes:
        fns = {v: (product(v), operands(m, k, n, v)) for v in VARIANTS}
        gflops = {v: [] for v in VARIANTS}
        for r in range(rounds):
            for v in VARIANTS if r % 2 == 0 else VARIANTS[::-1]:
                fn, (a, b) = fns[v]
                _, _, med = timeit(fn, a, b, repeats=5, inner=10)
                gflops[v].append(2 * m * k * n / med / 1e9)
        med = {v: float(np.median(g)) for v, g in gflops.items()}
        rows[f"{m}x{k}x{n}"] = dict(
            gflops_median=med, **{f"{v}_over_float32": med[v] / med["float32"] for v in VARIANTS[1:]}
        )
    return rows


def parse_run(text: str) -> dict:
    parts = text.split(":")
    if len(parts) != 3:
        raise SystemExit(f"error: run {text!r} is not ENV:AGENT:LEARNER (e.g. breakout:ad:pqn)")
    return dict(env=parts[0], agent=parts[1], learner=parts[2])


def measure_train(runs: list[dict], rounds: int) -> list[dict]:
    cfgs = [make_config(dict(run, matmul_dtype=d, progress=False)) for run in runs for d in ("float32", "bfloat16")]
    rows = bench_train_rounds(cfgs, rounds=rounds)
    out = []
    for i, run in enumerate(runs):
        f32, bf16 = rows[2 * i]["env_steps_per_s"], rows[2 * i + 1]["env_steps_per_s"]
        out.append(dict(run, float32=f32, bfloat16=bf16, bfloat16_over_float32=bf16 / f32))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", default="1024x1024x1024,128x1112x512")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--train", default="", help="ENV:AGENT:LEARNER,... (empty: products only)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    shapes = [parse_shape(s) for s in args.shapes.split(",")]
    runs = [parse_run(r) for r in args.train.split(",") if r]
    rows = measure(shapes, args.rounds)
    res = dict(device=str(jax.devices()[0]), jax=jax.__version__, rounds=args.rounds, shapes=rows)
    if runs:
        res["train"] = measure_train(runs, args.rounds)
    line = json.dumps(res)
    print(line)
    if args.out:
        args.out.write_text(line + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
