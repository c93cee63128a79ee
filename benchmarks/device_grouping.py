"""Where a run's numbers start to depend on how many devices share the runs.

    python -m benchmarks.device_grouping [--chunks N]

Not a timing: the evidence behind README's sharding guarantee. In one process
with 4 forced host devices it runs the cpu Breakout preset on ``devices=4`` (4
seeds, one per device) and on ``devices=1`` with 4 seeds (4 runs per device) and
with 1 seed (1 run per device), and compares every leaf of seed 0's
``TrainState`` bit for bit, after the warm-up (acting and replay writes only)
and after ``N`` train chunks (updates). Then the agent's update alone (3 updates
of one random batch, one run per device) on a mesh of 1 and of 4. Prints one
JSON line: how many leaves differ and the largest absolute difference.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

FORCED = 4


def _leaves(tree) -> dict:
    import jax
    import numpy as np

    if hasattr(tree, "key"):
        tree = tree._replace(key=jax.random.key_data(tree.key))
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(p): np.asarray(x)[0] for p, x in flat}


def _compare(a: dict, b: dict) -> dict:
    import numpy as np

    diff = [k for k in a if not np.array_equal(a[k], b[k])]
    worst = max((float(np.max(np.abs(a[k].astype(np.float64) - b[k]))) for k in diff), default=0.0)
    return dict(leaves=len(a), differ=len(diff), max_abs_diff=worst, first=diff[:3])


def _run_states(devices: int, seeds: int, chunks: int) -> tuple[dict, dict]:
    from lfjax.config import make_config
    from lfjax.drivers import driver

    cfg = make_config(env="breakout", preset="cpu", num_seeds=seeds, seed=3, progress=False, devices=devices)
    s = driver.setup(cfg)
    carry = driver.warm_up(s, driver.initial(s))
    warm = _leaves(driver.to_host(s.layout, carry.state))
    for _ in range(chunks):
        carry, _ = driver.step(s, carry)
    return warm, _leaves(driver.to_host(s.layout, carry.state))


def _update_alone(devices: int) -> dict:
    import jax
    import jax.numpy as jnp

    from lfjax.agents import lf
    from lfjax.config import make_config
    from lfjax.drivers import sharding
    from lfjax.kernels.network import init_network
    from lfjax.kernels.replay import Transition

    cfg = make_config(env="breakout", preset="cpu")
    spec = lf.net_spec(cfg, 400, 3)
    agent = lf.make_lf_agent(cfg, 400, 3)
    layout_kind = lf.layout_of(cfg)
    b = cfg.batch_size

    def one(kd):
        ks = jax.random.split(jax.random.wrap_key_data(kd), 8)
        p, t = (init_network(k, spec, layout_kind) for k in ks[:2])
        sparse = (b, 1, 400)  # MinAtar-like observations: a few ones
        batch = Transition(
            obs=(jax.random.uniform(ks[2], sparse) < 0.05).astype(jnp.float32),
            action=jax.random.randint(ks[3], (b, 1), 0, 3),
            reward=jax.random.normal(ks[4], (b, 1)),
            terminated=jnp.zeros((b, 1), bool),
            next_obs=(jax.random.uniform(ks[5], sparse) < 0.05).astype(jnp.float32),
            is_first=jnp.zeros((b, 1), bool),
            context=jnp.abs(jax.random.normal(ks[6], (b, 1, spec.num_cells, spec.w_max))),
        )
        s = agent.init_opt(p)
        for _ in range(3):
            p, s, _ = agent.update(p, t, s, batch)
        return p

    layout = sharding.make_layout(devices, devices)
    kd = jax.random.key_data(jax.random.split(jax.random.key(0), devices))
    return _leaves(sharding.local(layout, sharding.shard_runs(layout, one, (True,))(kd)))


def inner(chunks: int) -> dict:
    warm4, trained4 = _run_states(FORCED, FORCED, chunks)  # one run per device
    out = dict(preset="cpu Breakout, seed 0's TrainState against devices=4 with 4 seeds", chunks=chunks)
    cases = (("devices=1, 4 seeds (4 runs per device)", FORCED), ("devices=1, 1 seed (1 run per device)", 1))
    for name, seeds in cases:
        warm1, trained1 = _run_states(1, seeds, chunks)
        out[name] = dict(after_warmup=_compare(warm1, warm4), after_train_chunks=_compare(trained1, trained4))
    out["update alone, 1 run per device, mesh of 1 against mesh of 4"] = _compare(
        _update_alone(1), _update_alone(FORCED)
    )
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    chunks = int(argv[argv.index("--chunks") + 1]) if "--chunks" in argv else 1
    if "--inner" in argv:
        print(json.dumps(inner(chunks)))
        return 0
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={FORCED}", JAX_PLATFORMS="cpu")
    args = [sys.executable, "-m", "benchmarks.device_grouping", "--inner", "--chunks", str(chunks)]
    res = subprocess.run(args, env=env, capture_output=True, text=True, timeout=3600)
    if res.returncode != 0:
        raise SystemExit(f"device_grouping failed: {res.stderr[-2000:]}")
    print(res.stdout.strip().splitlines()[-1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
