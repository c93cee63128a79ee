"""Does XLA CPU run two independent chains of small products side by side?

    python -m benchmarks.chains [--rows 128] [--width 128] [--depth 8] [--rounds 5] [--reps 50]

LF's update is a chain of small products (each cell's forward needs the cell
below's output), and ``benchmarks.matmul_shapes`` found XLA CPU running each of
them on about one core. Where a program holds two chains that share nothing,
the runtime could run them on the two cores at once. This times, in
interleaved rounds (medians of ``--reps`` calls per round):

- ``one chain``: ``--depth`` products ``[rows, width] x [width, width]``, a tanh
  after each;
- ``two chains``: two such chains in one program, independent (their own inputs
  and weights);
- ``one chain, twice the rows``: the same work as two chains, as one chain of
  ``2 * rows`` rows;
- ``two chains on two devices``: the two chains ``shard_map``ped over two forced
  host devices (a child process), as ``data_shards=2`` splits an update.

Prints one JSON line. ``two chains / one chain`` near 2 means the runtime ran
them one after the other; near 1, side by side.
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from benchmarks.timing import child_json, interleaved_medians


def chain(x, ws):
    for w in ws:
        x = jnp.tanh(x @ w)
    return x


def inputs(rows: int, width: int, depth: int, n: int):
    """``n`` independent chains' inputs ``[n, rows, width]`` and weights ``[n, depth, width, width]``."""
    kx, kw = jax.random.split(jax.random.key(0))
    x = jax.random.normal(kx, (n, rows, width))
    ws = jax.random.normal(kw, (n, depth, width, width)) / np.sqrt(width)
    return x, ws


def repeated(fn, args, reps: int):
    """A function of no arguments: ``fn(*args)`` ``reps`` times, blocking on the last."""
    jax.block_until_ready(fn(*args))

    def call():
        for _ in range(reps):
            out = fn(*args)
        jax.block_until_ready(out)

    return call


def one_device_calls(rows: int, width: int, depth: int, reps: int) -> dict:
    x1, w1 = inputs(rows, width, depth, 1)
    x2, w2 = inputs(rows, width, depth, 2)
    one = jax.jit(lambda x, ws: chain(x[0], list(ws[0])))
    two = jax.jit(lambda x, ws: (chain(x[0], list(ws[0])), chain(x[1], list(ws[1]))))
    wide = jax.jit(lambda x, ws: chain(x.reshape(2 * rows, width), list(ws[0])))
    return {
        "one chain": repeated(one, (x1, w1), reps),
        "two chains": repeated(two, (x2, w2), reps),
        "one chain, twice the rows": repeated(wide, (x2, w2), reps),
    }


def two_device_call(rows: int, width: int, depth: int, reps: int):
    mesh = Mesh(np.array(jax.devices()[:2]), ("d",))
    spec = PartitionSpec("d")
    x, ws = (jax.device_put(a, NamedSharding(mesh, spec)) for a in inputs(rows, width, depth, 2))
    fn = jax.jit(
        jax.shard_map(lambda x, ws: chain(x[0], list(ws[0]))[None], mesh=mesh, in_specs=(spec, spec), out_specs=spec)
    )
    return repeated(fn, (x, ws), reps)


def child_two_devices(args) -> float:
    """The two-device row's median seconds, from a child process that has two host devices."""
    opts = [f"--{k}={getattr(args, k)}" for k in ("rows", "width", "depth", "rounds", "reps")]
    return child_json("benchmarks.chains", ["--child", *opts], 2)["seconds"]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=128)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        med = interleaved_medians({"two": two_device_call(args.rows, args.width, args.depth, args.reps)}, args.rounds)
        print(json.dumps(dict(seconds=med["two"])))
        return {}
    med = interleaved_medians(one_device_calls(args.rows, args.width, args.depth, args.reps), args.rounds)
    med["two chains on two devices"] = child_two_devices(args)
    us = {k: v / args.reps * 1e6 for k, v in med.items()}
    res = dict(
        rows=args.rows,
        width=args.width,
        depth=args.depth,
        cores=os.cpu_count(),
        us_per_call=us,
        two_chains_over_one=us["two chains"] / us["one chain"],
        two_devices_over_one=us["two chains on two devices"] / us["one chain"],
    )
    for k, v in us.items():
        print(f"{k:28s} {v:8.0f} us  ({v / us['one chain']:.2f}x one chain)", flush=True)
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
