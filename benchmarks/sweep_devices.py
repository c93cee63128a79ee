"""A 16-point hyperparameter sweep on 1 versus 4 forced host devices.

    python -m benchmarks.sweep_devices [--quick]

The device count of a process is fixed when XLA starts, so this re-runs
itself with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` and times
the same sweep (4 lr x 4 gamma, one seed each: 16 runs) with ``devices=1``
and ``devices=4`` in that one process: train chunks per second after
compile, env steps of all runs. Prints one JSON line. On a CPU, forced host
devices share the same cores, so this measures what sharding the run axis
costs or gains there, not the scaling of real accelerators.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

from benchmarks.timing import timed_chunks
from lfjax.config import make_config

FORCED = 4


def config(quick: bool, devices: int):

    return make_config(
        agent="lf",
        env="breakout",
        layers=(16, 16) if quick else (64, 32, 32),
        num_envs=4 if quick else 8,
        batch_size=32 if quick else 64,
        train_every=4,
        total_steps=4000 if quick else 40_000,
        learning_starts=1000 if quick else 4000,
        log_interval=1000 if quick else 4000,
        buffer_size=10_000,
        num_seeds=1,
        progress=False,
        devices=devices,
        sweep=(("lr", (1e-4, 3e-4, 1e-3, 3e-3)), ("gamma", (0.9, 0.95, 0.99, 0.995))),
    )


def measure(quick: bool, devices: int, chunks: int) -> dict:

    cfg = config(quick, devices)
    return dict(
        devices=devices,
        **timed_chunks(cfg, chunks),
        layers=list(cfg.layers),
        batch=cfg.batch_size,
        num_envs=cfg.num_envs,
    )


def inner(quick: bool) -> dict:
    chunks = 2 if quick else 4
    rows = [measure(quick, d, chunks) for d in (1, FORCED)]
    return dict(
        rows=rows,
        speedup_4_over_1=rows[1]["env_steps_per_s"] / rows[0]["env_steps_per_s"],
        forced_host_devices=FORCED,
        cpu_count=os.cpu_count(),
    )


def run_forced(quick: bool) -> dict:
    """Run :func:`inner` in a subprocess with 4 forced host devices; its JSON."""
    # The caller's XLA flags go through (the test suite compiles at -O0); the device count is added last.
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={FORCED}".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    args = [sys.executable, "-m", "benchmarks.sweep_devices", "--inner"] + (["--quick"] if quick else [])
    res = subprocess.run(args, env=env, capture_output=True, text=True, timeout=1200)
    if res.returncode != 0:
        raise RuntimeError(f"sweep_devices failed: {res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    quick = "--quick" in argv
    out = inner(quick) if "--inner" in argv else run_forced(quick)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
