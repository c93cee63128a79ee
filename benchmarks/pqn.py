"""The replay-free learner's speed (issue 16), side by side in one sitting.

    python -m benchmarks.pqn            # Breakout and CartPole at PQN's settings (~5 minutes on 2 cores)
    python -m benchmarks.pqn --quick    # tiny sizes (the test suite's check)

Rows, each the median env steps/s of train chunks timed in interleaved rounds
(:func:`benchmarks.timing.bench_train_rounds`): ``learner=pqn`` for lf,
ad and the matched MLP (dqn) at PQN's settings, the same with **one** update
per rollout (so: the acting, the rollout's targets and almost no updates,
the speed "without the updates"), and the replay learner's cpu preset for lf,
ad and dqn beside them. Each row also gives the time its learner's experiment
budget (``experiments.definitions.BUDGETS["cpu"]``: 10M steps for pqn on MinAtar,
1M for the replay learner) takes at that speed, one seed. Writes ``benchmarks/results/<date>-<host>-pqn.json`` and
``benchmarks/PQN.md`` (``--out DIR`` to write elsewhere).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import socket
from pathlib import Path

import jax

from benchmarks.timing import bench_train_rounds
from experiments.definitions import BUDGETS
from lfjax.config import make_config

# PQN's settings, one update per rollout: what the learner costs without its updates
ONE_UPDATE = dict(num_epochs=1, num_minibatches=1)


def configs(env: str, quick: bool) -> list[tuple[str, object]]:
    """(label, config) of every row for ``env``."""
    tiny = dict(layers=(16, 8), num_envs=8, rollout_steps=8, num_minibatches=4, log_interval=256) if quick else {}
    rows = []
    for agent in ("lf",) if quick else ("lf", "ad", "dqn"):
        base = dict(agent=agent, env=env, learner="pqn", progress=False, total_steps=10_000_000, **tiny)
        rows.append((f"pqn {agent}", make_config(base)))
        rows.append((f"pqn {agent}, 1 update per rollout", make_config(dict(base, **ONE_UPDATE))))
    replay_tiny = dict(layers=(16, 8), total_steps=4000, learning_starts=1000, log_interval=1000) if quick else {}
    for agent in ("lf",) if quick else ("lf", "ad", "dqn"):
        cfg = make_config(agent=agent, env=env, progress=False, **replay_tiny)
        rows.append((f"replay {agent} (cpu preset)", cfg if quick else make_config(cfg.to_dict(), log_interval=8_000)))
    return rows


def run(quick: bool) -> dict:
    res = dict(
        meta=dict(
            date=datetime.datetime.now().isoformat(timespec="seconds"),
            host=socket.gethostname(),
            jax=jax.__version__,
            device=str(jax.devices()[0]),
            cpu_count=os.cpu_count(),
            quick=quick,
        ),
        rows=[],
    )
    for env in ("breakout",) if quick else ("breakout", "cartpole"):
        labelled = configs(env, quick)
        rows = bench_train_rounds([c for _, c in labelled], rounds=2 if quick else 3)
        for (label, cfg), row in zip(labelled, rows, strict=True):
            row.update(
                label=label,
                learner=cfg.learner,
                updates_per_rollout=cfg.num_epochs * cfg.num_minibatches if cfg.learner == "pqn" else None,
                rollout_steps=cfg.rollout_steps if cfg.learner == "pqn" else None,
            )
            res["rows"].append(row)
            print(label, env, f"{row['env_steps_per_s']:.0f} env steps/s", flush=True)
    return res


def render_md(res: dict, json_name: str) -> str:
    m = res["meta"]
    lines = [
        "# The replay-free learner's speed (learner=pqn)",
        "",
        f"`python -m benchmarks.pqn` on {m['host']} ({m['cpu_count']} CPUs, {m['device']}), jax {m['jax']}, "
        f"{m['date']}. Raw figures: `results/{json_name}`. Env steps per second of train chunks (all envs of"
        " one seed), median of interleaved rounds; compile and warm-up apart.",
        "",
        "| env | row | envs | layers | env steps/s | its experiments' budget at this speed |",
        "|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        sps = r["env_steps_per_s"]
        budget = BUDGETS["cpu"].steps_for(r["env"], r["learner"])
        lines.append(
            f"| {r['env']} | {r['label']} | {r['num_envs']} | {r['layers']} | {sps:,.0f} "
            f"| {budget / 1e6:g}M steps: {budget / sps / 60:.1f} min |"
        )
    by = {(r["env"], r["label"]): r["env_steps_per_s"] for r in res["rows"]}
    lines += ["", "Ratios in this sitting:", ""]
    for env in sorted({r["env"] for r in res["rows"]}):
        for agent in ("lf", "ad"):
            full, dqn = by.get((env, f"pqn {agent}")), by.get((env, "pqn dqn"))
            replay = by.get((env, f"replay {agent} (cpu preset)"))
            if full and dqn:
                lines.append(f"- {env}: pqn {agent} / pqn dqn (backprop, matched MLP): {full / dqn:.2f}x")
            if full and replay:
                lines.append(f"- {env}: pqn {agent} / replay {agent}, env steps per second: {full / replay:.1f}x")
    if m["quick"]:
        lines += ["", "(--quick: tiny sizes, not a measurement)"]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny sizes: checks the benchmark runs")
    ap.add_argument("--out", default=str(Path(__file__).parent))
    args = ap.parse_args(argv)
    res = run(args.quick)
    out = Path(args.out)
    (out / "results").mkdir(parents=True, exist_ok=True)
    stamp = datetime.date.today().isoformat()
    path = out / "results" / f"{stamp}-{socket.gethostname()}-pqn{'-quick' if args.quick else ''}.json"
    path.write_text(json.dumps(res, indent=2))
    (out / ("PQN-quick.md" if args.quick else "PQN.md")).write_text(render_md(res, path.name))
    print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
