"""Does XLA CPU hang when a 2-device program with an all-reduce is called back to back?

    python -m benchmarks.collective_queue [--calls 16,30,34,200] [--rounds 20] [--trials 3] [--nproc 0,4]

Each trial is a fresh process on a CPU split into 2 XLA devices: ``rounds`` times,
``calls`` calls of one small ``shard_map`` program (a scan of 20 steps, each with a
``pmean`` over the devices, its state donated) without looking at their results,
then a wait on the last. XLA CPU lets 32 programs per device wait to run, and the
launch of one more holds one of its client's threads until a slot frees; with as
many client threads as cores (2 here) that can leave no thread for one device's
part of an earlier program, whose other part waits at the all-reduce for ever
(README, Data shards; why ``lfjax.drivers.driver.step`` keeps one chunk in flight).
A trial that has not finished within ``--timeout`` seconds counts as hung and is
killed. ``--nproc N`` starts the trial with ``PJRT_NPROC=N`` (0: unset), which
sizes XLA CPU's client and intra-op thread pools. Prints one JSON row per
(calls, nproc): trials, hung, and the seconds of the trials that finished.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from lfjax.drivers.sharding import with_collective_timeout

SCRIPT = r"""
import sys
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
calls, rounds = int(sys.argv[1]), int(sys.argv[2])
mesh = Mesh(np.asarray(jax.devices()[:2]), ("data",))
def body(x):
    def step(c, _):
        g = jax.lax.pmean(jnp.tanh(c @ c.T) @ c, "data")
        return c + 1e-3 * g, None
    return jax.lax.scan(step, x, None, length=20)[0]
f = jax.jit(jax.shard_map(body, mesh=mesh, in_specs=P("data"), out_specs=P("data"), check_vma=False),
            donate_argnums=0)
x = jax.device_put(jnp.full((128, 64), 0.01), NamedSharding(mesh, P("data")))
x = f(x).block_until_ready()  # compiled
for _ in range(rounds):
    for _ in range(calls):
        x = f(x)
    x.block_until_ready()
"""


def trial(calls: int, rounds: int, nproc: int, timeout: float) -> float | None:
    """Seconds the trial took, or None if it hung (killed after ``timeout``)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    # the flag makes a hang wait for the kill rather than end the process at XLA's 40 s
    env["XLA_FLAGS"] = with_collective_timeout("--xla_force_host_platform_device_count=2")
    env.pop("PJRT_NPROC", None)
    if nproc:
        env["PJRT_NPROC"] = str(nproc)
    t0 = time.perf_counter()
    try:
        out = subprocess.run(
            [sys.executable, "-c", SCRIPT, str(calls), str(rounds)], env=env, capture_output=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return None
    if out.returncode != 0:
        raise RuntimeError(out.stderr.decode()[-2000:])
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", default="16,30,34,200", help="comma-separated calls per round")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--nproc", default="0", help="comma-separated PJRT_NPROC values (0: unset)")
    ap.add_argument("--timeout", type=float, default=90.0, help="seconds before a trial counts as hung")
    args = ap.parse_args(argv)
    for nproc in (int(v) for v in args.nproc.split(",")):
        for calls in (int(v) for v in args.calls.split(",")):
            took = [trial(calls, args.rounds, nproc, args.timeout) for _ in range(args.trials)]
            done = [round(t, 1) for t in took if t is not None]
            row = dict(calls=calls, rounds=args.rounds, nproc=nproc, trials=len(took), hung=len(took) - len(done))
            print(json.dumps(dict(row, seconds=done)), flush=True)


if __name__ == "__main__":
    main()
