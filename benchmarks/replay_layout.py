"""Why lfjax's replay is time-major with an unbatched write index.

Times one replay write per vectorised env step inside ``lax.scan`` (as the
harness does), vmapped over 2 seeds, for: flashbax's env-major trajectory
buffer (if installed), an env-major ``[E, T]`` layout, and lfjax's
time-major layout written with a batched and with an unbatched index; with
the buffer donated to the jitted call (default) or not (``--no-donate``, as
lfjax's CLI calls its chunks).

    python -m benchmarks.replay_layout [--no-donate] [--transitions 200000] [--steps 50]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp


def _time(fn, state, steps):
    """ms per write, amortised over one call of ``steps`` writes."""
    out = fn(state)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    out = fn(out)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / steps * 1e3


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--transitions", type=int, default=200_000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--no-donate", action="store_true", help="as the harness calls its chunks: no donation")
    args = ap.parse_args(argv)
    donate = () if args.no_donate else 0
    E, T, N, S = args.envs, args.transitions // args.envs, 2, args.steps
    item = {"obs": jnp.ones((E, 400), jnp.uint8), "ctx": jnp.ones((E, 3, 256), jnp.float32)}
    results = {}

    def scan_writes(write, state, t0):
        def body(c, i):
            return write(c, i), None

        return jax.lax.scan(body, state, t0 + jnp.arange(S))[0]

    # env-major [E, T]: the time slot is axis 1
    def env_major(data, t):
        return jax.tree.map(lambda d, x: jax.lax.dynamic_update_index_in_dim(d, x, t % T, 1), data, item)

    def time_major(data, t):
        return jax.tree.map(lambda d, x: jax.lax.dynamic_update_index_in_dim(d, x, t % T, 0), data, item)

    def em():
        return jax.tree.map(lambda x: jnp.zeros((N, E, T, *x.shape[1:]), x.dtype), item)

    def tm():  # a fresh buffer per variant: the timed functions donate theirs
        return jax.tree.map(lambda x: jnp.zeros((N, T, E, *x.shape[1:]), x.dtype), item)

    # batched index: the write position lives in each seed's carry
    f = jax.jit(jax.vmap(lambda d, t: scan_writes(env_major, d, t)), donate_argnums=donate)
    results["env_major_batched_index"] = _time(lambda s: f(s, jnp.zeros(N, jnp.int32)), em(), S)
    f = jax.jit(jax.vmap(lambda d, t: scan_writes(time_major, d, t)), donate_argnums=donate)
    results["time_major_batched_index"] = _time(lambda s: f(s, jnp.zeros(N, jnp.int32)), tm(), S)
    f = jax.jit(jax.vmap(lambda d, t: scan_writes(time_major, d, t), in_axes=(0, None)), donate_argnums=donate)
    results["time_major_unbatched_index (lfjax)"] = _time(lambda s: f(s, jnp.int32(0)), tm(), S)
    try:
        import flashbax as fbx

        buf = fbx.make_trajectory_buffer(
            add_batch_size=E,
            sample_batch_size=8,
            sample_sequence_length=1,
            period=1,
            min_length_time_axis=1,
            max_size=args.transitions,
        )
        st = jax.vmap(lambda _: buf.init(jax.tree.map(lambda x: x[0], item)))(jnp.arange(N))

        def fb(s):
            def body(c, _):
                return buf.add(c, jax.tree.map(lambda x: x[:, None], item)), None

            return jax.lax.scan(body, s, None, S)[0]

        results["flashbax_trajectory_buffer"] = _time(jax.jit(jax.vmap(fb), donate_argnums=donate), st, S)
    except ImportError:
        results["flashbax_trajectory_buffer"] = None
    print(
        json.dumps(
            {"ms_per_step": results, "transitions": args.transitions, "envs": E, "seeds": N, "jax": jax.__version__},
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
