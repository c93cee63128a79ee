"""Throughput on the current machine, side by side in one run.

    python -m benchmarks.throughput            # full (over 20 minutes on 2 cores with the anchors; ~26 on 2026-12-15)
    python -m benchmarks.throughput --quick    # tiny sizes (the test suite's check)

Writes ``benchmarks/results/<date>-<host>.json`` and ``benchmarks/RESULTS.md``
(``--out DIR`` to write elsewhere). Every figure: compiled, after warm-up,
``jax.block_until_ready``, min and median over repeats; compile time apart.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import socket
import subprocess
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks import anchors, data_shards, seed_devices, sweep_devices
from benchmarks.timing import (
    QUICK_TRAIN,
    TINY_RUN,
    baseline_train,
    bench_acting,
    bench_env_alone,
    bench_train,
    bench_train_rounds,
    fake_batch,
    matmul_peak,
    memory_bandwidth,
    timeit,
    updates_in_scan,
)
from lfjax import envs
from lfjax.agents import lf as lf_mod
from lfjax.agents import make_agent
from lfjax.agents.accounting import accounting
from lfjax.config import make_config


def bench_updates(cfgs, spec, repeats, n=20):
    """Update rows for ``cfgs``, timed *interleaved*: each round calls every
    config's scan of ``n`` updates once, so that a drift of the machine's speed
    (seen on this VM: the same DQN update ran 139 and 226 updates/s in two runs
    of this benchmark) moves all rows alike instead of whichever ran then."""
    items = []
    for cfg in cfgs:
        agent = make_agent(cfg, spec)
        params = agent.init(jax.random.key(0))
        args = (params, agent.init_opt(params))
        many = updates_in_scan(agent, fake_batch(agent, spec, cfg.batch_size, agent.seq_len), n)
        t0 = time.perf_counter()
        jax.block_until_ready(many(*args))
        items.append((cfg, agent, many, args, time.perf_counter() - t0, []))
    for _ in range(repeats):
        for *_, many, args, _, times in items:
            t0 = time.perf_counter()
            jax.block_until_ready(many(*args))
            times.append(time.perf_counter() - t0)
    rows = []
    for cfg, agent, _, _, comp, times in items:
        med, best = float(np.median(times)), float(np.min(times))
        acc = accounting(cfg, spec)
        rows.append(
            dict(
                agent=cfg.agent,
                batch=cfg.batch_size,
                context=cfg.context,
                layer_update=cfg.layer_update if cfg.agent != "dqn" else "-",
                layers=list(cfg.layers),
                num_params=agent.num_params,
                updates_per_s=n / med,
                updates_per_s_best=n / best,
                compile_s=comp,
                update_macs=acc.update_macs,
                model_gflops=2 * acc.update_macs * n / med / 1e9,
            )
        )
    return rows


def bench_vmap_vs_loop(layers, spec, repeats, batch=256):
    cfg = make_config(agent="lf", layers=layers, batch_size=batch, layer_update="vmap")
    nspec = lf_mod.net_spec(cfg, spec.obs_dim, spec.num_actions)
    agent = make_agent(cfg, spec)
    params = agent.init(jax.random.key(0))
    b = fake_batch(agent, spec, batch, 1)
    u, a, y = jax.jit(lambda p: lf_mod.prepare(p, p, nspec, b, 0.99, False, "stored"))(params)
    res = {}
    for name, fn in (("vmapped", lf_mod.local_grads), ("looped", lf_mod.local_grads_looped)):
        f = jax.jit(lambda p, fn=fn: fn(p, nspec, u, a, y, "mse"))
        comp, best, med = timeit(f, params, repeats=repeats, inner=10)
        res[name] = dict(grads_per_s=1 / med, compile_s=comp)
    res["speedup_vmapped_over_looped"] = res["vmapped"]["grads_per_s"] / res["looped"]["grads_per_s"]
    res["layers"] = list(layers)
    return res


AD_REF = dict(
    agent="ad",
    env="breakout",
    num_envs=1,
    layers=(128, 96, 96),
    batch_size=512,
    context="burn_in",
    context_len=10,
    train_every=2,
    learning_starts=2000,
    total_steps=40_000,
    log_interval=1000,
    progress=False,
)
# (label, lfjax overrides on AD_REF, which anchor, its arguments). The rows
# that share an anchor setting are timed right before it.
ANCHOR_ROWS = (
    ("ad reference settings (batch 512, burn-in 10)", {}, "ad", dict(batch=512, short=1400, long=2600)),
    ("ad reference settings, stored activations", dict(context="stored"), "ad", dict(batch=512, short=1400, long=2600)),
    ("ad reference settings at batch 32", dict(batch_size=32), "ad", dict(batch=32, short=2000, long=6000)),
    (
        "dqn_minatar paper settings, torch 1 thread",
        dict(agent="dqn_minatar", batch_size=32, train_every=1),
        "dqn",
        dict(threads=1, short=8000, long=18000),
    ),
    (
        "dqn_minatar paper settings, torch 2 threads",
        dict(agent="dqn_minatar", batch_size=32, train_every=1),
        "dqn",
        dict(threads=2, short=8000, long=18000),
    ),
)


def bench_anchors(rows=ANCHOR_ROWS):
    """lfjax's rows and the anchors' in one sitting: ``(rows, None)``, or ``([], reason)``
    when the anchors are not installed (:mod:`benchmarks.anchors`)."""
    found, why = anchors.find()
    if found is None:
        print(f"anchors: skipped: {why}", flush=True)
        return [], why
    out, measured = [], {}
    for label, over, kind, args in rows:
        r = bench_train(make_config(dict(AD_REF, **over)), chunks=1)
        key = (kind, tuple(sorted(args.items())))
        if key not in measured:  # the anchor right after the first lfjax row of its setting
            try:
                a = anchors.ad_reference(found, **args) if kind == "ad" else anchors.minatar_dqn(found, **args)
            except (RuntimeError, subprocess.TimeoutExpired) as e:  # keep the sitting's other rows
                print(f"anchor {kind} {args}: {e}", flush=True)
                measured[key] = None
            else:
                measured[key] = a["env_steps_per_s"] if kind == "ad" else a["frames_per_s"]
                print(a, flush=True)
        if measured[key] is None:
            continue
        r.update(label=label, anchor=kind, anchor_env_steps_per_s=measured[key])
        r["ratio"] = r["env_steps_per_s"] / r["anchor_env_steps_per_s"]
        out.append(r)
        print(r, flush=True)
    return out, None


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny sizes: checks the benchmark runs")
    ap.add_argument("--out", default=str(Path(__file__).parent))
    ap.add_argument(
        "--baseline",
        metavar="COMMIT",
        help="also time LF's training rows at COMMIT (a git worktree), in this sitting, beside today's; "
        "several as COMMIT,COMMIT (the first is the issue's 2x target, the others are shown beside it)",
    )
    ap.add_argument("--render", metavar="JSON", help="only rewrite RESULTS.md from a results file of an earlier run")
    args = ap.parse_args(argv)
    if args.render:
        path = Path(args.render)
        (Path(args.out) / "RESULTS.md").write_text(render_md(json.loads(path.read_text()), path.name))
        return
    q = args.quick
    rep = 2 if q else 5
    spec = envs.make_env("breakout")
    lf_layers = (32, 16) if q else (256, 128, 128)
    res = dict(
        meta=dict(
            date=datetime.datetime.now().isoformat(timespec="seconds"),
            host=socket.gethostname(),
            jax=jax.__version__,
            jaxlib=jax.lib.__version__ if hasattr(jax.lib, "__version__") else jax.__version__,
            device=str(jax.devices()[0]),
            cpu_count=os.cpu_count(),
            platform=platform.platform(),
            quick=q,
        )
    )
    res["matmul_peak"] = matmul_peak(256 if q else 1024)
    res["memory_bandwidth"] = memory_bandwidth(4 if q else 64)
    print("matmul peak", res["matmul_peak"], "memory", res["memory_bandwidth"], flush=True)

    # 1. update step, LF vs matched DQN
    rows = []
    # --quick checks that every kind of row is made and rendered, each layout once
    # (every row is a compilation, and the test suite runs --quick)
    update_rows = (
        (("lf", "stored", "vmap"), ("lf", "stored", "fused"), ("lf", "burn_in", "loop"), ("dqn", "stored", "vmap"))
        if q
        else tuple((a, c, lu) for a, c in (("lf", "stored"), ("lf", "burn_in")) for lu in ("vmap", "loop", "fused"))
        + (("dqn", "stored", "vmap"),)
    )
    for batch in (32,) if q else (32, 256):
        cfgs = [
            make_config(agent=agent, layers=lf_layers, batch_size=batch, context=context, layer_update=lu)
            for agent, context, lu in update_rows
        ]
        rows += bench_updates(cfgs, spec, 2 * rep)
        for r in rows[-len(cfgs) :]:
            print(r, flush=True)
    for r in rows:
        r["mfu"] = r["model_gflops"] / res["matmul_peak"]["gflops_median"]
    res["update"] = rows
    by = {(r["agent"], r["context"], r["layer_update"], r["batch"]): r["updates_per_s"] for r in rows}
    res["update_ratio_lf_over_dqn"] = {
        f"{ctx}_{lu}_batch{b}": by[("lf", ctx, lu, b)] / by[("dqn", "stored", "-", b)]
        for (a, ctx, lu, b) in by
        if a == "lf"
    }

    # 2. vmapped vs looped per-layer gradients
    res["vmap_vs_loop"] = [
        bench_vmap_vs_loop(ls, spec, rep, batch=32 if q else 256)
        for ls in (((16, 16), (32, 16)) if q else ((200, 200, 200), (400, 200, 200)))
    ]
    print(res["vmap_vs_loop"], flush=True)

    # 4. whole training throughput, and the env alone
    tiny = QUICK_TRAIN if q else {}
    res["train"] = []
    baselines = [c for c in (args.baseline or "").split(",") if c]
    for env in ("breakout",) if q else ("breakout", "seaquest"):
        cfgs = []
        for agent, lu in (
            (("lf", "fused"), ("dqn", "vmap"))
            if q
            else (("lf", "fused"), ("lf", "loop"), ("lf", "vmap"), ("dqn", "vmap"))
        ):
            cfg = make_config(agent=agent, env=env, progress=False, layer_update=lu, **tiny)
            cfgs.append(cfg if q else make_config(dict(cfg.to_dict(), log_interval=8_000)))
        base = []

        def baseline(i, env=env, base=base):
            if i != 0:  # between the first and second rounds
                return
            # today's commit too, the baseline's way (a fresh process): the long-lived
            # process of this sitting ran today's row ~9% slower than a fresh one
            # (2026-12-17: 0.91x in the sitting; python -m benchmarks.commits_ab
            # e337a94,6068b19 --rounds 4 gave 1405 against 1394 env steps/s)
            for commit in ("HEAD", *baselines) if baselines else ():
                try:
                    row = baseline_train(commit, env, tiny)
                except (RuntimeError, subprocess.CalledProcessError) as e:  # keep the sitting's other rows
                    print(f"baseline {commit}: {e}", flush=True)
                    continue
                if commit == "HEAD":
                    row.update(layer_update=f"fused @ {row.pop('baseline')} (today, a fresh process)", fresh_head=True)
                base.append(row)

        rows = bench_train_rounds(cfgs, rounds=2 if q else 3, between=baseline)
        res["train"] += rows[:1] + base + rows[1:]
        for r in rows[:1] + base + rows[1:]:
            print(r, flush=True)
    res["env_alone"] = [
        bench_env_alone(e, steps=200 if q else 2000) for e in (("breakout",) if q else ("breakout", "seaquest"))
    ]

    # 5. seed scaling: N seeds vmapped vs N one after another
    res["seed_scaling"] = []
    base = TINY_RUN
    for n in (2,) if q else (1, 4, 16):
        vm = bench_train(make_config(dict(base, num_seeds=n)))
        one = bench_train(make_config(dict(base, num_seeds=1)))
        kept = bench_train(make_config(dict(base, num_seeds=n)), donate=False)
        res["seed_scaling"].append(
            dict(
                seeds=n,
                vmapped_steps_per_s=vm["env_steps_per_s"],
                sequential_steps_per_s=one["env_steps_per_s"],
                speedup=vm["env_steps_per_s"] / one["env_steps_per_s"],
                vmapped_not_donated_steps_per_s=kept["env_steps_per_s"],
                donation_speedup=vm["env_steps_per_s"] / kept["env_steps_per_s"],
            )
        )
        print(res["seed_scaling"][-1], flush=True)
    # acting alone (no updates), the same seeds: how much of the machine one seed leaves
    n = res["seed_scaling"][-1]["seeds"]
    acting = dict(base, total_steps=4 * base["learning_starts"], learning_starts=3 * base["learning_starts"])
    res["seed_scaling_acting"] = dict(
        seeds=n,
        vmapped_steps_per_s=bench_acting(make_config(dict(acting, num_seeds=n))),
        one_seed_steps_per_s=bench_acting(make_config(dict(acting, num_seeds=1))),
    )
    sa = res["seed_scaling_acting"]
    sa["speedup"] = sa["vmapped_steps_per_s"] / sa["one_seed_steps_per_s"]
    print(sa, flush=True)

    # 6. against the anchors (DESIGN 4), run here, one after the other with lfjax's rows
    if not q:
        res["anchors"], res["anchors_skipped"] = bench_anchors()

    # 7. a 16-point sweep sharded over 1 vs 4 forced host devices (a subprocess: XLA_FLAGS)

    res["sweep_devices"] = sweep_devices.run_forced(q)
    print(res["sweep_devices"], flush=True)

    # 8. an experiment's seeds on 1 device vs one forced host device per seed (subprocesses;
    # minutes each, so not in --quick: the renderer is tested on a recorded result)
    if not q:
        res["seed_devices"] = [
            seed_devices.run(env="breakout", agent=a, learner="replay", seeds=3, chunks=3) for a in ("lf", "ad")
        ]
        print(res["seed_devices"], flush=True)

    # 9. one seed on 1 device vs data_shards=2 (the CLI's default for one seed on 2+ cores),
    # LF and its matched DQN alike (subprocesses, minutes: not in --quick)
    if not q:
        res["data_shards"] = [
            data_shards.run(env="breakout", agent=a, shards=2, rounds=2, chunks=3) for a in ("lf", "dqn")
        ]
        print(res["data_shards"], flush=True)

    out = Path(args.out)
    (out / "results").mkdir(parents=True, exist_ok=True)
    stamp = datetime.date.today().isoformat()
    path = out / "results" / f"{stamp}-{socket.gethostname()}{'-quick' if q else ''}.json"
    path.write_text(json.dumps(res, indent=2))
    (out / ("RESULTS-quick.md" if q else "RESULTS.md")).write_text(render_md(res, path.name))
    print(f"wrote {path}")
    return res


def seed_devices_lines(results: list[dict]) -> list[str]:
    """RESULTS.md's section from :func:`benchmarks.seed_devices.run`'s results."""
    lines = [
        "",
        "## An experiment's seeds: 1 device vs one forced host device per seed (cpu preset, train chunks)",
        "",
        "`python -m benchmarks.seed_devices`; what `experiments.run`'s `cpu_devices=auto` does.",
        "",
        "| env | agent | seeds | 1 device, env steps/s (all seeds) | 1 device per seed | speedup |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        one, split = r["rows"]
        lines.append(
            f"| {r['env']} | {r['agent']} | {r['seeds']} | {one['env_steps_per_s']:.0f} | "
            f"{split['env_steps_per_s']:.0f} | {r['speedup']:.2f}x |"
        )
    return lines


def data_shards_lines(results: list[dict]) -> list[str]:
    """RESULTS.md's section from :func:`benchmarks.data_shards.run`'s results, and LF's
    ratio to the matched DQN at each setting when both were run."""
    lines = [
        "",
        "## One seed on 1 device vs `data_shards=2` (cpu preset, train chunks)",
        "",
        "`python -m benchmarks.data_shards`; `data_shards=auto`, the CLI's default, is 2 for one seed on 2+ cores.",
        "",
        "| env | agent | 1 device, env steps/s | data_shards=2 | speedup |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        rate = r["env_steps_per_s"]
        lines.append(f"| {r['env']} | {r['agent']} | {rate['1']:.0f} | {rate['2']:.0f} | {r['speedup']:.2f}x |")
    by = {(r["env"], r["agent"]): r["env_steps_per_s"] for r in results}
    for env in dict.fromkeys(e for e, _ in by):
        if (env, "lf") in by and (env, "dqn") in by:
            lf, dqn = by[(env, "lf")], by[(env, "dqn")]
            lines += [
                "",
                f"LF / DQN on {env}: {lf['1'] / dqn['1']:.2f}x on 1 device, {lf['2'] / dqn['2']:.2f}x on 2 shards.",
            ]
    return lines


def render_md(res, json_name):
    m = res["meta"]
    lines = [
        "# Throughput results",
        "",
        f"`python -m benchmarks.throughput` on {m['host']} ({m['cpu_count']} CPUs, {m['device']}), "
        f"jax {m['jax']}, {m['date']}. Raw figures: `results/{json_name}`.",
        "",
        f"float32 matmul peak ({res['matmul_peak']['n']}^2, jitted): "
        f"{res['matmul_peak']['gflops_median']:.1f} GFLOP/s (median); memory bandwidth (elementwise pass over "
        f"{res['memory_bandwidth']['mbytes']} MB, read + write): "
        f"{res['memory_bandwidth']['gbytes_per_s_median']:.1f} GB/s.",
        "",
        "## Update step (compiled, 20 updates per call; median of rounds that call every row once each, interleaved)",
        "",
        "| agent | context | layer_update | batch | params | MMACs/update | updates/s | model GFLOP/s | MFU |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["update"]:
        lines.append(
            f"| {r['agent']} | {r['context']} | {r['layer_update']} | {r['batch']} | {r['num_params']:,} | "
            f"{r['update_macs'] / 1e6:.0f} | "
            f"{r['updates_per_s']:.1f} | "
            f"{r['model_gflops']:.1f} | {100 * r['mfu']:.0f}% |"
        )
    lines += [
        "",
        "LF / matched DQN update speed: "
        + ", ".join(f"{k} {v:.2f}x" for k, v in res["update_ratio_lf_over_dqn"].items()),
        "",
    ]
    lines += [
        "## Vmapped vs looped per-layer gradients",
        "",
        "| layers | vmapped grads/s | looped grads/s | speedup |",
        "|---|---|---|---|",
    ]
    for r in res["vmap_vs_loop"]:
        lines.append(
            f"| {r['layers']} | {r['vmapped']['grads_per_s']:.1f} | {r['looped']['grads_per_s']:.1f} | "
            f"{r['speedup_vmapped_over_looped']:.2f}x |"
        )
    lines += ["", "## Whole training (cpu preset, train phase)", "", "| env | agent | env steps/s |", "|---|---|---|"]
    for r in res["train"]:
        lu = f" (layer_update={r['layer_update']})" if r["layer_update"] != "-" else ""
        lines.append(f"| {r['env']} | {r['agent']}{lu} | {r['env_steps_per_s']:.0f} |")
    for r in res["env_alone"]:
        lines.append(f"| {r['env']} | env alone, random actions, {r['num_envs']} envs | {r['env_steps_per_s']:.0f} |")
    lines += [
        "",
        "## Seed scaling (tiny LF run)",
        "",
        "| seeds | vmapped steps/s | 1 seed steps/s | speedup | vmapped, state not donated | donation gain |",
        "|---|---|---|---|---|---|",
    ]
    for r in res["seed_scaling"]:
        lines.append(
            f"| {r['seeds']} | {r['vmapped_steps_per_s']:.0f} | {r['sequential_steps_per_s']:.0f} | "
            f"{r['speedup']:.2f}x | {r['vmapped_not_donated_steps_per_s']:.0f} | {r['donation_speedup']:.2f}x |"
        )
    sa = res["seed_scaling_acting"]
    lines += [
        "",
        f"Acting alone (warm-up chunks: env steps, acting forward, replay writes; no updates): {sa['seeds']} seeds "
        f"vmapped {sa['vmapped_steps_per_s']:.0f} env steps/s, 1 seed {sa['one_seed_steps_per_s']:.0f}: "
        f"{sa['speedup']:.2f}x.",
    ]
    if "seed_devices" in res:
        lines += seed_devices_lines(res["seed_devices"])
    if "data_shards" in res:
        lines += data_shards_lines(res["data_shards"])
    if "sweep_devices" in res:
        sd = res["sweep_devices"]
        lines += [
            "",
            f"## 16-point sweep (4 lr x 4 gamma), 1 vs {sd['forced_host_devices']} forced host devices "
            f"({sd['cpu_count']} CPUs)",
            "",
            "| devices | env steps/s (all runs) | chunk s (median) | first chunk s (compile incl.) |",
            "|---|---|---|---|",
        ]
        for r in sd["rows"]:
            lines.append(
                f"| {r['devices']} | {r['env_steps_per_s']:.0f} | {r['chunk_s_median']:.2f} | "
                f"{r['first_chunk_s_incl_compile']:.1f} |"
            )
        lines += ["", f"Speedup 4 over 1 device: {sd['speedup_4_over_1']:.2f}x"]
    lines += ["", "## Against the anchors, measured in this sitting (DESIGN 4)", ""]
    if res.get("anchors"):
        names = {"ad": "AD reference (ad-paper 45a5b96)", "dqn": "MinAtar DQN (PyTorch)"}
        lines += [
            "Each anchor ran right after the first lfjax row of its setting (`benchmarks/anchors.py`).",
            "",
            "| setting | lfjax env steps/s | anchor | anchor env steps/s | ratio |",
            "|---|---|---|---|---|",
        ]
        for r in res["anchors"]:
            lines.append(
                f"| {r['label']} | {r['env_steps_per_s']:.1f} | {names[r['anchor']]} | "
                f"{r['anchor_env_steps_per_s']:.1f} | {r['ratio']:.2f}x |"
            )
    else:
        lines.append(f"Skipped: {res.get('anchors_skipped') or 'not run (--quick)'}.")
    lines += render_targets(res)
    return "\n".join(lines) + "\n"


# What limits each missed target, as measured (benchmarks/NOTES.md has the detail).
LIMITS = {
    "lf_update": (
        "The LF update does the matched DQN's MACs (the update table's MMACs column) but in a chain: "
        "the targets' forward over s_t+1 needs every cell's h_t from the forward over s_t, so its "
        "products run one after another where DQN's three forwards are independent and share the two "
        "cores; and each cell adds its own small ops (the per-action tanh heads, LayerNorm, an optimiser "
        "step). On one core the gap narrows (python -m benchmarks.components under taskset -c 0)."
    ),
    "train": (
        "The update is most of a training step at the cpu preset (4 updates of 128 per vectorised step "
        "of 16 envs); see the update rows. Seaquest's 6 actions make the heads a larger share, and its "
        "env (~18k steps/s alone, 16 envs) about 5% of LF's step. A chunk's wall is its op time over "
        "~1.25-1.3 threads, ops busy 93-94% of it (python -m benchmarks.chunk_trace, 2026-12-20, Breakout "
        "at 48cd52e): per update LF 3.42 ms of op time against DQN's 2.43, dots 2.23 against 1.85 ms "
        "(73 products against 20: three cells' smaller ones, the largest cell 0's per-action heads, "
        "[128, 384]) and other fusions 0.93 against 0.44 ms (222 ops against 89: the heads' tanh, "
        "LayerNorm, each cell's loss and clipping); the LayerNorm backward's slow reductions are gone "
        "(0.42 -> 0.03 ms, its custom VJP). With data_shards=2, the CLI's default for one seed, the two "
        "shards' halves of every product run side by side: see the data_shards table."
    ),
    "ad": (
        "AD's cell reads its whole input through 8 attention heads (w_z1, w_z2: ~5x an LF cell's MACs "
        "at equal width) and at batch 32 its Adam step over ~1.9M parameters is memory-bound (the "
        "bandwidth above); with burn-in every update runs the stack over 10 past steps first. Acting "
        "one env at a time reads every parameter per env step (python -m benchmarks.components "
        "--agent ad --layers 128,96,96 --batch 32)."
    ),
    "dqn_minatar": "One env, one update of 32 per env step: per-op dispatch of a small conv net.",
    "baseline": (
        "Removing the padded layout's slices and write-backs, the heads' transposes and the taken "
        "action's scatter was the part of the update that was overhead; what is left is the chain of "
        "products described for the update row, which no layout change removes."
    ),
}

# issue 15: (anchor row label, required ratio)
ANCHOR_TARGETS = {
    "ad reference settings (batch 512, burn-in 10)": 3,
    "ad reference settings, stored activations": 4,
    "ad reference settings at batch 32": 4,
    "dqn_minatar paper settings, torch 1 thread": 4,
    "dqn_minatar paper settings, torch 2 threads": 4,
}


def targets(res) -> list[dict]:
    """The issue's targets against this run's figures (the best layer_update for LF)."""
    out = []

    def add(key, target, measured, met):
        out.append(dict(key=key, target=target, measured=measured, met=met))

    ratio = res["update_ratio_lf_over_dqn"]
    for b in sorted({r["batch"] for r in res["update"]}):
        best = max((v, k) for k, v in ratio.items() if k.startswith("stored_") and k.endswith(f"_batch{b}"))
        add(
            "lf_update",
            f"LF update >= 1.0x matched DQN, stored, batch {b}",
            f"{best[0]:.2f}x ({best[1].split('_')[1]})",
            best[0] >= 1.0,
        )
    train = [r for r in res["train"] if not r.get("baseline") and not r.get("fresh_head")]
    for env in dict.fromkeys(r["env"] for r in train):
        rows = {(r["agent"], r["layer_update"]): r["env_steps_per_s"] for r in train if r["env"] == env}
        lf_best = max((v, lu) for (a, lu), v in rows.items() if a == "lf")
        dqn = rows.get(("dqn", "-"))
        if dqn:
            add(
                "train",
                f"LF training >= 1.0x DQN, cpu preset, {env}",
                f"{lf_best[0] / dqn:.2f}x ({lf_best[1]})",
                lf_best[0] >= dqn,
            )
        # the first baseline commit is the target's; later ones are only shown in the table
        base = [r for r in res["train"] if r.get("baseline") and r["env"] == env][:1]
        if base:
            # like with like: today's commit in a fresh process where the sitting has it
            head = [r for r in res["train"] if r.get("fresh_head") and r["env"] == env]
            now = head[0]["env_steps_per_s"] if head else rows[("lf", "fused")]
            how = ", both in a fresh process" if head else ""
            add(
                "baseline",
                f"LF training >= 2x commit {base[0]['baseline']}, cpu preset, {env}",
                f"{now / base[0]['env_steps_per_s']:.2f}x ({now:.0f} against {base[0]['env_steps_per_s']:.0f}{how})",
                now >= 2 * base[0]["env_steps_per_s"],
            )
    for r in res.get("anchors", []):
        need = ANCHOR_TARGETS[r["label"]]
        add(
            "ad" if r["anchor"] == "ad" else "dqn_minatar",
            f"{r['label']} >= {need}x the anchor",
            f"{r['env_steps_per_s']:.1f} against {r['anchor_env_steps_per_s']:.1f} env steps/s, {r['ratio']:.2f}x",
            r["ratio"] >= need,
        )
    return out


def render_targets(res) -> list[str]:
    rows = targets(res)
    lines = ["", "## Targets (issue 15)", "", "| target | measured | met |", "|---|---|---|"]
    lines += [f"| {t['target']} | {t['measured']} | {'yes' if t['met'] else '**no**'} |" for t in rows]
    missed = list(dict.fromkeys(t["key"] for t in rows if not t["met"]))
    if missed:
        lines += ["", "What limits the missed ones:", ""]
        first_missed = {k: next(t["target"] for t in rows if t["key"] == k and not t["met"]) for k in missed}
        lines += [f"- {first_missed[k]}: {LIMITS.get(k, 'not profiled yet.')}" for k in missed]
    return lines


if __name__ == "__main__":
    main()
