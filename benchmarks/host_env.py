"""What the original numpy MinAtar costs against gymnax's, in one sitting.

    python -m benchmarks.host_env [--game breakout] [--seeds 3] [--rounds 3] [--quick]

The same run on gymnax's game and on ``gymnasium:MinAtar/<Game>-v1`` (stepped
on the host through ``jax.pure_callback``, :mod:`lfjax.host_env`), at the
``numpy-minatar`` experiment's config (the cpu preset's LF, its seeds vmapped
in one device). Three rows per env, in env steps per second of all seeds:
whole training (one train chunk per env per round, alternating, the median),
acting alone (the warm-up chunks: acting and replay writes, no updates) and the
env alone (random actions in a jitted scan). Writes
``benchmarks/results/<date>-<host>-host-env.json``, which ``experiments.report``
puts beside the experiment's returns. Nothing else should run while it does.
"""

from __future__ import annotations

import argparse
import datetime
import json
import socket
from pathlib import Path

import jax

from benchmarks.timing import bench_acting, bench_env_alone, bench_train_rounds
from experiments.definitions import RunSpec, run_overrides
from lfjax.config import make_config
from lfjax.env_names import numpy_minatar_id

# a train chunk of 8,000 env steps per seed (the throughput rows' size); --quick: tiny
CHUNK = 8_000
QUICK = dict(layers=(8, 8), num_envs=4, batch_size=16, buffer_size=2_000, learning_starts=500, log_interval=500)


def configs(game: str, seeds: int, quick: bool) -> list:
    """The experiment's run on each env (gymnax first), cut to what the rounds time."""
    over = run_overrides(RunSpec(game, "lf", "cpu"))
    over.update(num_seeds=seeds, log_interval=CHUNK, checkpoint_every=0)
    over.update(QUICK if quick else {})
    cfg = make_config(over)
    over["total_steps"] = cfg.learning_starts + 100 * cfg.log_interval
    return [make_config(dict(over, env=env)) for env in (game, numpy_minatar_id(game))]


def acting_config(cfg):
    """``cfg`` with every timed chunk a warm-up chunk (no updates)."""
    chunk = cfg.log_interval
    return make_config(dict(cfg.to_dict(), learning_starts=4 * chunk, total_steps=6 * chunk))


def ratios(rows: list[dict]) -> dict:
    """numpy over gymnax, per measure (rows: gymnax's first)."""
    g, n = rows
    return {k: n[f"{k}_env_steps_per_s"] / g[f"{k}_env_steps_per_s"] for k in ("train", "acting", "env_alone")}


def run(game: str = "breakout", seeds: int = 3, rounds: int = 3, quick: bool = False) -> dict:
    cfgs = configs(game, seeds, quick)
    train = bench_train_rounds(cfgs, rounds=rounds)
    rows = []
    for cfg, t in zip(cfgs, train, strict=True):
        rows.append(
            dict(
                env=cfg.env,
                num_seeds=cfg.num_seeds,
                num_envs=cfg.num_envs,
                train_env_steps_per_s=t["env_steps_per_s"],
                train_rounds=t["env_steps_per_s_rounds"],
                acting_env_steps_per_s=bench_acting(acting_config(cfg)),
                env_alone_env_steps_per_s=bench_env_alone(
                    cfg.env, num_envs=cfg.num_envs * cfg.num_seeds, steps=100 if quick else 2000
                )["env_steps_per_s"],
            )
        )
        print(rows[-1], flush=True)
    meta = dict(
        date=datetime.datetime.now().isoformat(timespec="seconds"),
        host=socket.gethostname(),
        jax=jax.__version__,
        quick=quick,
        rounds=rounds,
    )
    return dict(meta=meta, game=game, rows=rows, ratios=ratios(rows))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--game", default="breakout")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="tiny sizes: checks the plumbing, times nothing")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    res = run(args.game, args.seeds, args.rounds, args.quick)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = f"{datetime.date.today().isoformat()}-{socket.gethostname()}{'-quick' if args.quick else ''}"
    path = out / f"{stamp}-host-env.json"
    path.write_text(json.dumps(res, indent=2) + "\n")
    for k, v in res["ratios"].items():
        print(f"numpy over gymnax, {k}: {v:.2f}x")
    print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
