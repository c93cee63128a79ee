"""A long sharded run repeats bit for bit on the same device count (its own file, so
that ``--dist loadfile`` can give it a worker of its own)."""

import json

from tests.helpers import cli_check, cli_env, cli_train

# What sharding guarantees (README, Sweeps, devices and hosts): on one machine, the same
# device count gives the same numbers bit for bit, however long the run. Another device
# count is another compiled program (a mesh of 4 is partitioned, a mesh of 1 is not) whose
# float rounding differs from the first update on, even at one run per device, so there
# only the distribution is shared. Checked at 10k steps of Breakout with LayerNorm, where
# rounding has had time to flip actions (the issue saw a flip by step 3.6k).
LONG = [
    "env=breakout",
    "total_steps=10000",
    "num_seeds=4",
    "seed=3",
    "layers=[16,8,8]",
    "num_envs=4",
    "batch_size=16",
    "buffer_size=4000",
    "learning_starts=500",
    "eval_episodes=2",
    "eval_max_steps=100",
    "eval_per_cell=false",
    "checkpoint_every=0",
    "progress=false",
]


def test_the_same_device_count_repeats_a_long_sharded_run_bit_for_bit(tmp_path):
    dirs = [tmp_path / "a", tmp_path / "b"]
    procs = [cli_train([*LONG, f"out={d}"], cli_env(devices=4)) for d in dirs]
    for p in procs:
        assert "on 4 device(s)" in cli_check(p)
    a, b = ((d / "metrics.csv").read_bytes() for d in dirs)
    assert a == b and len(a.splitlines()) > 100
    pa, pb = ((d / "checkpoint" / "params.msgpack").read_bytes() for d in dirs)
    assert pa == pb
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in dirs)
    for k in ("train_return", "final_return", "greedy_return", "eval_return_per_head"):
        assert sa[k] == sb[k], k
