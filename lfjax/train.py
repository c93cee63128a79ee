"""``python -m lfjax.train key=value ...``, and the trainer under its documented name.

``from lfjax.train import make_train, make_trainer, seed_keys, ...`` gives the
names of :mod:`lfjax.learners.trainer`; run as a module this is the command line
(:func:`lfjax.run.run_cli`). The trainer lives apart so that the CLI imports it
and it imports nothing of the CLI.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":
    # A multi-process launch must reach jax.distributed.initialize, and data_shards
    # the CPU's split into devices, before anything touches the XLA backend, and
    # importing gymnax (envs) does.
    from lfjax.config import ConfigError
    from lfjax.drivers.sharding import initialize_from_env, raise_collective_timeout, split_cpu_for_data_shards
    from lfjax.drivers.threefry import unroll_threefry_on_cpu
    from lfjax.io.cache import enable_compile_cache

    try:
        raise_collective_timeout()  # any run may split its devices (devices=, data_shards, hosts)
        initialize_from_env()
        split_cpu_for_data_shards(sys.argv[1:])
        enable_compile_cache()
        unroll_threefry_on_cpu()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)

from lfjax.learners.trainer import (
    TRAIN_RETURN_FRACTION,
    ChunkMetrics,
    EvalResult,
    SeedBatched,
    Trainer,
    TrainOutput,
    TrainState,
    activation_norm,
    epsilon_greedy,
    linear_epsilon,
    make_train,
    make_trainer,
    policy_heads,
    seed_batched,
    seed_keys,
    split_run_key,
    tail_return,
)

__all__ = [
    "TRAIN_RETURN_FRACTION",
    "ChunkMetrics",
    "EvalResult",
    "SeedBatched",
    "TrainOutput",
    "TrainState",
    "Trainer",
    "activation_norm",
    "epsilon_greedy",
    "linear_epsilon",
    "main",
    "make_train",
    "make_trainer",
    "policy_heads",
    "seed_batched",
    "seed_keys",
    "split_run_key",
    "tail_return",
]


def main(argv: list[str] | None = None) -> int:
    from lfjax.run import run_cli

    return run_cli(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
