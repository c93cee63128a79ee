"""Whole training at the cpu preset under each ``layer_update``, side by side.

    python -m benchmarks.layer_update [--agent ad] [--env breakout] [--learner replay|pqn]
                                      [--modes loop,fused] [--seeds 1] [--rounds 5] [--out FILE] [--quick]

The cpu preset picks one ``layer_update`` per agent and task family (on MinAtar
``fused`` for LF and AD since this sitting; ``loop`` for AD on classic control).
The lone-update timings of :mod:`benchmarks.components` rank the modes outside
the training loop, where XLA schedules them differently; this times
the train chunks of the preset's run itself (after warm-up and compile) with
only ``layer_update`` changed, every mode one chunk per round so that a drift
of the machine's speed moves all alike, and gives each one's median and its
ratio to the preset's mode. Nothing else should run while it does.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.timing import QUICK_TRAIN, bench_train_rounds
from lfjax.config import CHOICES, ConfigError, make_config

QUICK_PQN = dict(num_envs=8, rollout_steps=16, num_minibatches=4)  # rollouts that fit QUICK_TRAIN's steps


def configs(agent: str, env: str, modes: list[str], seeds: int, quick: bool, learner: str = "replay") -> list:
    """The preset's run of ``agent`` on ``env`` (with ``learner``'s settings) once per mode:
    only ``layer_update`` differs."""
    quick_sizes = dict(QUICK_TRAIN, **(QUICK_PQN if learner == "pqn" else {})) if quick else {}
    base = dict(env=env, agent=agent, preset="cpu", learner=learner, num_seeds=seeds, **quick_sizes)
    return [make_config(dict(base, layer_update=m)) for m in modes]


def ratios(rows: list[dict], preset_mode: str) -> dict[str, float]:
    """Each mode's env steps per second over the preset's mode's."""
    base = next(r["env_steps_per_s"] for r in rows if r["layer_update"] == preset_mode)
    return {r["layer_update"]: r["env_steps_per_s"] / base for r in rows}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", default="ad", choices=("lf", "ad"))
    ap.add_argument("--env", default="breakout")
    ap.add_argument("--learner", default="replay", choices=CHOICES["learner"])
    ap.add_argument("--modes", default="loop,fused", help=f"of {', '.join(CHOICES['layer_update'])}")
    ap.add_argument("--seeds", type=int, default=1, help="vmapped seeds of the run (1: the default command)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", help="also write the JSON here")
    ap.add_argument("--quick", action="store_true", help="tiny sizes: checks the plumbing, times nothing")
    args = ap.parse_args(argv)
    modes = args.modes.split(",")
    try:
        cfgs = configs(args.agent, args.env, modes, args.seeds, args.quick, args.learner)
    except ConfigError as e:
        ap.error(str(e))
    preset_mode = make_config(dict(env=args.env, agent=args.agent, preset="cpu", learner=args.learner)).layer_update
    rows = bench_train_rounds(cfgs, rounds=args.rounds)
    res = dict(
        agent=args.agent,
        env=args.env,
        learner=args.learner,
        seeds=args.seeds,
        preset_layer_update=preset_mode,
        quick=args.quick,
        rows=rows,
        ratio_to_preset=ratios(rows, preset_mode) if preset_mode in modes else {},
    )
    for r in rows:
        print(
            f"{args.env} {args.agent} learner={args.learner} layer_update={r['layer_update']}: "
            f"{r['env_steps_per_s']:,.0f} env steps/s "
            f"(rounds {', '.join(f'{x:,.0f}' for x in r['env_steps_per_s_rounds'])})",
            flush=True,
        )
    for mode, x in res["ratio_to_preset"].items():
        print(f"  {mode} / {preset_mode} (the preset's): {x:.3f}x")
    print(json.dumps(res))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
