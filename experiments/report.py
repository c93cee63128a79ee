"""Figures and RESULTS.md from the run store: ``python -m experiments.report [root=DIR]``.

Reads whatever runs exist (finished or not), so it can be rerun at any time;
``experiments.run`` calls it after every sweep.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments import paper
from experiments.aggregate import aggregate, cell_heads, curve_mean_se, difference, learning_curves, mean_se
from experiments.definitions import (
    BUDGETS,
    EXPERIMENTS,
    MINATAR_GAMES,
    NUMPY_SUFFIX,
    VARIANTS,
    base_game,
    run_dir,
    runs_of,
    variant_learner,
)
from lfjax.config import make_config, run_shape, wants_help

DEFAULT_ROOT = Path(__file__).resolve().parent / "results"
PROTOCOL = (
    "v2. MinAtar protocol (sticky actions 0.1, no episode cap; Freeway's 2500-step clock; gym's limits for "
    "classic control, with the same sticky actions 0.1, which the paper's classic tasks do not have). Epsilon "
    "anneals linearly over `eps_fraction x total_steps` env steps starting at the first update (the AD "
    "reference's schedule; the MinAtar cpu preset over half the run, 20k-520k of 1M: the schedule of the paper's "
    "5M-step curves when read at 1M). Two metrics per seed: **train**, the paper's: the mean return of the "
    "training episodes completed in the last 5% of env steps (epsilon at its floor), compared with the paper's "
    "curves read at the same step count (`experiments/paper.py`); **eval**, the reference's `evaluate_policy`: the "
    "mean of `eval_episodes` (64) episodes after training at epsilon 0.05, acting policy of the agent (for lf/ad "
    "the mean of the cells' Q-values under the cpu preset). Across seeds: mean +- standard error, and IQM with a "
    "95% percentile-bootstrap interval (2000 resamples). Learning curves: training-episode returns per log "
    "interval, mean +- SE across seeds; the paper's AD at the budget's step count is marked. The runs before "
    "this protocol (epsilon annealed from step 0, eval only) are kept in `results/v1/` with their own RESULTS."
)


def train_return(rec: RunRecord) -> list[float]:
    """Per seed, the paper's metric: from summary.json, or from metrics.csv for runs that predate it."""
    if rec.summary and "train_return" in rec.summary:
        return list(rec.summary["train_return"])
    from lfjax.train import tail_return

    n = int(rec.config["num_seeds"])
    steps, curves = learning_curves(rec.rows, n)
    eps = np.zeros((n, len(steps)))
    col = {int(st): i for i, st in enumerate(steps)}
    for r in rec.rows:
        eps[int(r["seed"]), col[int(r["env_steps"])]] = float(r["episodes"])
    return [float(x) for x in tail_return(eps, curves)]


@dataclass
class RunRecord:
    name: str
    budget: str
    game: str
    variant: str
    config: dict
    rows: list = field(default_factory=list)
    summary: dict | None = None
    wall_seconds: float = 0.0  # over all sittings
    diverged: str | None = None  # the divergence message, if the run diverged
    evals: list = field(default_factory=list)  # evals.csv rows (eval_every): every head along the run
    staleness: dict | None = None  # staleness.json (experiments.staleness): a stored-context run's contexts measured

    @property
    def done(self) -> bool:
        return self.summary is not None

    @property
    def steps_done(self) -> int:
        return max((int(r["env_steps"]) for r in self.rows), default=0)


def load_run(path: Path, budget: str, game: str, variant: str) -> RunRecord | None:
    if not (path / "config.json").is_file():
        return None
    rec = RunRecord(path.name, budget, game, variant, json.loads((path / "config.json").read_text()))
    if (path / "metrics.csv").is_file():
        with open(path / "metrics.csv", newline="") as f:
            rec.rows = list(csv.DictReader(f))
    if (path / "summary.json").is_file():
        rec.summary = json.loads((path / "summary.json").read_text())
    if (path / "evals.csv").is_file():
        from lfjax.io.store import read_evals

        rec.evals = read_evals(path / "evals.csv")
    if (path / "staleness.json").is_file():
        rec.staleness = json.loads((path / "staleness.json").read_text())
    if (path / "diverged.json").is_file():
        rec.diverged = json.loads((path / "diverged.json").read_text())["message"]
    if (path / "sittings.json").is_file():
        rec.wall_seconds = sum(s["seconds"] for s in json.loads((path / "sittings.json").read_text()))
    elif rec.summary:
        rec.wall_seconds = rec.summary["wall_seconds"]
    return rec


def load_experiment(root: Path, name: str, budget: str) -> dict[tuple[str, str], RunRecord | None]:
    return {(s.game, s.variant): load_run(run_dir(root, s), budget, s.game, s.variant) for s in runs_of(name, budget)}


# ---------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------

LABELS = {
    "space_invaders": "SpaceInvaders",
    "mountain_car": "MountainCar",
    "cartpole": "CartPole",
    "lunar_lander": "LunarLander",
}


def _title(game: str) -> str:
    base = base_game(game)
    return LABELS.get(base, base.capitalize()) + (" (numpy MinAtar)" if base != game else "")


def _save(fig, path: Path, title: str) -> bool:
    """Title, layout, write (dpi 110) and close a figure; True (it was drawn)."""
    import matplotlib.pyplot as plt

    # wrapped to the figure's width (~13 characters an inch at this size): a one-panel
    # figure's title ran past both edges
    width = max(20, int(fig.get_size_inches()[0] * 13))
    fig.suptitle(textwrap.fill(title, width), fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_curves(runs: dict, games, variants, path: Path, title: str, learner: str = "replay") -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    games = [g for g in games if any(runs.get((g, v)) and runs[(g, v)].rows for v in variants)]
    if not games:
        return False
    fig, axes = plt.subplots(1, len(games), figsize=(4.2 * len(games), 3.4), squeeze=False)
    colors = dict(zip(variants, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    for ax, g in zip(axes[0], games, strict=True):
        for v in variants:
            rec = runs.get((g, v))
            if not rec or not rec.rows:
                continue
            steps, curves = learning_curves(rec.rows, int(rec.config["num_seeds"]))
            mean, se = curve_mean_se(curves)
            label = v + ("" if rec.done else " (diverged)" if rec.diverged else " (running)")
            ax.plot(steps, mean, color=colors[v], label=label, lw=1.4)
            ax.fill_between(steps, mean - se, mean + se, color=colors[v], alpha=0.2, lw=0)
            if rec.done:  # the eps 0.05 evaluation after training, mean +- SE over seeds
                a = aggregate(rec.summary["final_return"])
                ax.errorbar([steps[-1]], [a.mean], yerr=[0 if np.isnan(a.se) else a.se], fmt="o", color=colors[v], ms=4)
        at = max((int(r.config["total_steps"]) for r in (runs.get((g, v)) for v in variants) if r), default=0)
        ref_at = paper.reference_steps(base_game(g), at, learner)
        ref = paper.reference(base_game(g), ref_at)
        if ref is not None:
            for val, mk, lab in ((ref.ad, "*", "paper AD"), (ref.dqn, "x", "paper DQN")):
                if val is not None:
                    ax.plot([ref_at], [val], mk, color="black", ms=8, label=f"{lab} at {ref_at // 1000:,}k")
        ax.set_title(_title(g))
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("return")
    legend = {}  # every agent once, whichever panels it appears in
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(lab, h)
    axes[0][-1].legend(legend.values(), legend.keys(), fontsize=7, loc="best")
    return _save(fig, path, title)


def plot_per_cell(runs: dict, games, variant: str, path: Path, title: str) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [(g, runs.get((g, variant))) for g in games]
    recs = [(g, r) for g, r in recs if r and r.done and len(r.summary["eval_return_per_head"]) > 1]
    if not recs:
        return False
    fig, axes = plt.subplots(1, len(recs), figsize=(4.5 * len(recs), 3.4), squeeze=False)
    for ax, (g, r) in zip(axes[0], recs, strict=True):
        heads = [h for h in r.summary["eval_return_per_head"] if h != "act"]
        aggs = [aggregate(r.summary["eval_return_per_head"][h]) for h in heads]
        ax.bar(range(len(heads)), [a.mean for a in aggs], yerr=[0 if np.isnan(a.se) else a.se for a in aggs])
        ax.set_xticks(range(len(heads)), heads, rotation=30, fontsize=8)
        ax.set_title(f"{_title(g)} ({variant}, {r.summary['num_seeds']} seeds)")
        ax.grid(alpha=0.3, axis="y")
    axes[0][0].set_ylabel("final return (eps 0.05)")
    return _save(fig, path, title)


def plot_heads_along(runs: dict, games, variant: str, path: Path, title: str) -> bool:
    """Return of every head (each cell alone, the means of cells 0..i, the acting
    head) against env steps, from the evaluations along each run (evals.csv):
    when, if ever, the upper cells overtake the lower ones. Mean +- SE over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [(g, runs.get((g, variant))) for g in games]
    recs = [(g, r) for g, r in recs if r and r.evals]
    if not recs:
        return False
    fig, axes = plt.subplots(1, len(recs), figsize=(4.8 * len(recs), 3.6), squeeze=False)
    for ax, (g, r) in zip(axes[0], recs, strict=True):
        heads = list(dict.fromkeys(e["head"] for e in r.evals if e["head"] != "greedy"))
        for h in heads:
            steps = sorted({e["env_steps"] for e in r.evals if e["head"] == h})
            by = [[e["return_mean"] for e in r.evals if e["head"] == h and e["env_steps"] == st] for st in steps]
            ms = [mean_se(x) for x in by]
            m = np.array([a for a, _ in ms])
            se = np.nan_to_num(np.array([b for _, b in ms]))
            ax.plot(steps, m, marker="o", ms=3, lw=2.2 if h == "act" else 1.2, label=h)
            ax.fill_between(steps, m - se, m + se, alpha=0.12)
        n = len({e["seed"] for e in r.evals})
        ax.set_title(f"{_title(g)} ({variant}, {n} seeds)")
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("eval return (eps 0.05)")
    return _save(fig, path, title)


# ---------------------------------------------------------------------------
# RESULTS.md
# ---------------------------------------------------------------------------


def _fmt(x: float, digits: int = 1) -> str:
    # round first: a value that rounds to zero prints 0.0, not -0.0
    return "-" if x is None or not np.isfinite(x) else f"{round(float(x), digits) + 0.0:.{digits}f}"


def _cell(rec: RunRecord | None) -> str:
    """``train / eval``, each mean ± SE over seeds."""
    if rec is None:
        return "missing"
    if rec.diverged:
        return "diverged"
    if not rec.done:
        return f"running ({rec.steps_done:,}/{rec.config['total_steps']:,} steps)"
    t, e = aggregate(train_return(rec)), aggregate(rec.summary["final_return"])
    return f"{_fmt(t.mean)} ± {_fmt(t.se)} / {_fmt(e.mean)} ± {_fmt(e.se)}"


def _minutes(s: float) -> str:
    return f"{s / 60:.0f} min" if s >= 60 else f"{s:.0f} s"


def experiment_section(root: Path, name: str, budget: str, figures: list[str]) -> list[str]:
    exp = EXPERIMENTS[name]
    runs = load_experiment(root, name, budget)
    if not any(runs.values()):
        return []
    b = BUDGETS[budget]
    seeds = max(b.num_seeds, exp.min_seeds)
    lines = [f"## {name}, budget `{budget}`", "", exp.description + ".", ""]
    lines += [f"![{name} {budget}]({f})" for f in figures] + ([""] if figures else [])
    is_minatar = all(base_game(g) in MINATAR_GAMES for g in exp.games)
    pqn = exp.learner == "pqn"
    papers = ["paper AD", "paper DQN"] + (["MinAtar DQN"] if is_minatar else [])
    if pqn:  # set beside the paper's full budget (replay), and gymnax's PPO at 10M
        papers = [f"{p} (full budget)" for p in papers] + (["gymnax PPO, 10M"] if is_minatar else [])
    specs = {(sp.game, sp.variant): sp for sp in runs_of(name, budget)}
    head = ["game", "steps"] + [_variant_label(exp, v, specs.values()) for v in exp.variants] + papers
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in exp.games:
        steps, task = b.steps_for(g, exp.learner), base_game(g)
        ref = paper.reference_for(task, steps, exp.learner)
        row = [_title(g), f"{steps // 1000:,}k"] + [_cell(runs[(g, v)]) for v in exp.variants]
        vals = (ref.ad, ref.dqn) + ((ref.minatar_dqn,) if is_minatar else ()) if ref else (None,) * 3
        vals = vals[: 3 if is_minatar else 2] + ((paper.GYMNAX_PPO_10M.get(task),) if pqn and is_minatar else ())
        row += [f"~{x:g}" if x is not None else "-" for x in vals]
        lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        f"Ours: **train / eval** (see Protocol), mean ± SE over {seeds} seeds, budget `{budget}` (preset "
        f"`{b.preset}`). The paper's columns: its curves (training returns) read at "
        + ("its full budget (5M MinAtar, 1M classic)." if pqn else "the same step count."),
        "",
        "| run | seeds | env steps | train: mean ± SE | train IQM [95% CI] | train per seed | eval: mean ± SE "
        "| eval per seed | greedy | target (train) | wall (all sittings) | env steps/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    missing = []
    for (g, v), rec in runs.items():
        if rec is None or not rec.done:
            missing.append((specs[(g, v)], rec))
            continue
        s = rec.summary
        tr = train_return(rec)
        a, t = aggregate(s["final_return"]), aggregate(tr)
        learner = rec.config.get("learner", "replay")
        goal = paper.target(base_game(g), int(s["total_steps"]), rec.config["agent"], learner)
        met = "-" if goal is None else f"{goal:g}: " + ("met" if t.mean >= goal else f"missed by {goal - t.mean:.1f}")
        greedy = _fmt(float(np.mean(s["greedy_return"]))) if s.get("greedy_return") else "-"
        lines.append(
            f"| {rec.name} | {a.n} | {s['total_steps']:,} | {_fmt(t.mean)} ± {_fmt(t.se)} | "
            f"{_fmt(t.iqm)} [{_fmt(t.iqm_lo)}, {_fmt(t.iqm_hi)}] | {', '.join(_fmt(x) for x in tr)} | "
            f"{_fmt(a.mean)} ± {_fmt(a.se)} | {', '.join(_fmt(x) for x in s['final_return'])} | {greedy} | {met} | "
            f"{_minutes(rec.wall_seconds)} | {s['total_steps'] * a.n / max(rec.wall_seconds, 1e-9):.0f} |"
        )
    lines += heads_table(runs)
    if missing:
        # env steps per second (all seeds, all sittings) of each finished run, by (game, variant)
        rates = {
            (g, v): rec.summary["total_steps"] * len(rec.summary["final_return"]) / rec.wall_seconds
            for (g, v), rec in runs.items()
            if rec is not None and rec.done and rec.wall_seconds > 0
        }
        lines += [
            "",
            f"Still missing at budget `{budget}` (`python -m experiments.run {name} budget={budget}` "
            "continues; finished runs are skipped, a partial one resumes, one on LunarLander starts over):",
            "",
        ]
        for spec, rec in missing:
            v = spec.variant
            total = rec.config["total_steps"] if rec else 0
            if rec is None:
                state = "not started"
            elif rec.diverged:
                state = rec.diverged
            else:
                state = f"partial, {rec.steps_done:,} of {total:,} steps"
            steps = exp.steps_for(spec.game, v, budget)
            left = 1 - (rec.steps_done / steps if rec and not rec.diverged else 0)
            eta = _eta(rates, spec.game, v, steps * seeds * left)
            lines.append(f"- {spec.name}: {state}{eta}")
    return lines + [""]


def heads_table(runs: dict) -> list[str]:
    """The final evaluation of every head of each finished run that has more than one (each
    cell alone, the means of cells 0..i, the acting head), mean ± SE over seeds: the numbers
    of the per-cell figures, and what a claim about the cells reads."""
    recs = [r for r in runs.values() if r is not None and r.done and len(r.summary.get("eval_return_per_head", {})) > 1]
    if not recs:
        return []
    heads = list(dict.fromkeys(h for r in recs for h in r.summary["eval_return_per_head"]))
    lines = [
        "",
        "Final evaluation of every head (eps 0.05; each cell alone, the means of cells 0..i, and `act`, the"
        " head the run acts on), mean ± SE over seeds:",
        "",
        "| run | " + " | ".join(heads) + " |",
        "|---|" + "---|" * len(heads),
    ]
    for r in recs:
        per = r.summary["eval_return_per_head"]
        cells = []
        for h in heads:
            a = aggregate(per[h]) if h in per else None
            cells.append("-" if a is None else f"{_fmt(a.mean)} ± {_fmt(a.se)}")
        lines.append(f"| {r.name} | " + " | ".join(cells) + " |")
    return lines


def _family(variant: str) -> tuple[str, str]:
    return VARIANTS[variant]["agent"], variant_learner(variant)


def _eta(rates: dict[tuple[str, str], float], game: str, variant: str, work: float) -> str:
    """How long ``work`` env steps (all seeds) of ``variant`` on ``game`` take, from the finished
    runs' rates (``(game, variant) -> env steps/s``), naming the runs it reads. One agent's speed
    differs more by game than by variant (AD's Seaquest at about half its Asterix rate: the
    observation is 1,000 wide against 400), so this game's finished runs of the same agent and
    learner come first; without any, the variant's on the other games."""
    same_game = {k: r for k, r in rates.items() if k[0] == game and _family(k[1]) == _family(variant)}
    picked = same_game or {k: r for k, r in rates.items() if k[1] == variant}
    if not picked:
        return ""
    slow, fast = min(picked.values()), max(picked.values())
    more = _minutes(work / fast)
    speed = f"{fast:,.0f}"
    if len(picked) > 1:  # "82-105 min"
        more, speed = f"{more.removesuffix(' min')}-{_minutes(work / slow)}", f"{slow:,.0f}-{fast:,.0f}"
    family = " ".join(_family(variant))
    if same_game:
        source = f"the rate of {game}'s finished {family} runs ({', '.join(v for _, v in sorted(picked))})"
    else:
        source = f"{variant}'s rate on {', '.join(g for g, _ in sorted(picked))} (no {family} run on {game} yet)"
    return f"; ~{more} more at {source}: {speed} env steps/s"


def _variant_label(exp, variant: str, specs) -> str:
    """A variant's column head: with its steps where its runs' are not the budget's
    (``RunSpec.steps``, set by :func:`runs_of` from Experiment.steps_scale)."""
    own = {sp.steps for sp in specs if sp.variant == variant}
    if own == {0}:
        return variant
    if len(own) == 1:
        return f"{variant} ({own.pop() // 1000:,}k)"
    return f"{variant} ({dict(exp.steps_scale)[variant]:g}x steps)"


def beside_section(root: Path, name: str, budget: str, runs: dict) -> list[str]:
    """Each finished run of experiment ``name`` beside the finished run of the same game and
    agent in its ``beside`` experiment (the other learner): each one's budget, return and wall."""
    exp = EXPERIMENTS[name]
    other = EXPERIMENTS[exp.beside]
    theirs = load_experiment(root, other.name, budget)
    rows = []
    for g in (g for g in exp.games if g in other.games):
        for v in exp.variants:
            want = {k: x for k, x in VARIANTS[v].items() if k != "learner"}
            match = [r for r in other.variants if VARIANTS[r] == want]
            ours, their = runs.get((g, v)), theirs.get((g, match[0])) if match else None
            if not (ours and ours.done and their and their.done):  # a diverged run has no summary
                continue
            cells = []
            for rec in (their, ours):
                cells += [f"{rec.summary['total_steps'] // 1000:,}k", _cell(rec), _minutes(rec.wall_seconds)]
            rows.append(f"| {_title(g)} | {want['agent']} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    a, b = other.learner, exp.learner
    return [
        f"Beside the {a} learner (experiment `{other.name}`, the same games and agents, budget `{budget}`): "
        f"each learner at its own budget, train / eval (mean ± SE over seeds), and the wall of all its sittings. "
        "The walls come from different sittings and loads (most runs shared the 2 cores with another); "
        "speeds measured side by side in one sitting are in `benchmarks/PQN.md`.",
        "",
        f"| game | agent | {a}: env steps | {a}: train / eval | {a}: wall | {b}: env steps | {b}: train / eval "
        f"| {b}: wall |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]


# The ablations' claims (the paper's, section 5): (claim, what it compares, the ablated variant)
CLAIMS = (
    ("forward connections carry what the lower cells need", "full vs forward connections off", "-nofwd"),
    ("depth helps, though no error crosses cells", "full vs one cell of as many parameters", "-single"),
)


def claims_section(runs: dict, games, agents) -> list[str]:
    """Each claim of the ablations as a verdict per (game, full variant of ``agents``: an
    experiment's ``heads``): the difference of mean training returns (full minus
    ablated; for the upper cells, top cell minus bottom cell of the full run's final
    evaluation, paired by seed) with a 95% bootstrap interval over seeds. Supported:
    the interval is above 0."""
    lines = [
        "Claims (the paper: the full network ahead of each ablation, and its upper cells using what the lower "
        "compute). Difference of means with a 95% percentile-bootstrap interval over seeds; supported when the "
        "interval is above 0, not supported when below, else inconclusive at this budget.",
        "",
        "| claim | game | agent | full | other | difference [95% CI] | verdict | env steps |",
        "|---|---|---|---|---|---|---|---|",
    ]
    waiting, unequal = [], []
    for g in games:
        for agent in agents:
            full = runs.get((g, agent))
            # a partial run (no summary yet) has no steps to give
            done_steps = (full.summary or {}).get("total_steps") if full else None
            steps = f"{done_steps:,}" if done_steps else "-"
            for claim, what, suffix in CLAIMS:
                other = runs.get((g, agent + suffix))
                if not (full and full.done and other and other.done):
                    waiting.append(f"{claim} ({g}, {agent})")
                    continue
                other_steps = other.summary.get("total_steps")
                if done_steps != other_steps:
                    # a difference of returns at two budgets is not the ablation's
                    unequal.append(
                        f"{claim} ({g}, {agent}: {done_steps:,} against {agent + suffix}'s {other_steps:,} steps)"
                    )
                    continue
                a, b = train_return(full), train_return(other)
                d = difference(a, b)
                lines.append(
                    f"| {claim} ({what}) | {_title(g)} | {agent} | {_fmt(np.mean(a))} | {_fmt(np.mean(b))} "
                    f"| {_fmt(d.diff)} [{_fmt(d.lo)}, {_fmt(d.hi)}] | {d.verdict()} | {steps} |"
                )
            if not (full and full.done):
                waiting.append(f"upper cells ({g}, {agent})")
                continue
            per_head = full.summary["eval_return_per_head"]
            cells = cell_heads(per_head)
            top, bottom = np.array(per_head[cells[-1]]), np.array(per_head[cells[0]])
            d = difference(top - bottom, np.zeros_like(top))
            lines.append(
                f"| the upper cells use what the lower compute ({cells[-1]} vs cell0, final eval) | {_title(g)} "
                f"| {agent} | {_fmt(top.mean())} | {_fmt(bottom.mean())} | {_fmt(d.diff)} [{_fmt(d.lo)}, "
                f"{_fmt(d.hi)}] | {d.verdict()} | {steps} |"
            )
    if unequal:
        lines += ["", "Not compared (the runs' budgets differ): " + "; ".join(unequal) + "."]
    if waiting:
        lines += ["", "Waiting for runs: " + "; ".join(waiting) + "."]
    return lines + [""]


def stored_context_age(config: dict) -> tuple[float, float]:
    """How old a sampled transition's stored context is once the replay is full, as (env
    steps, updates): the acting net wrote it that long before the update that reads it
    (:meth:`lfjax.kernels.replay.Buffer.mean_age`)."""
    from lfjax.kernels.replay import make_buffer

    cfg = make_config(config)
    buf = make_buffer(cfg.buffer_size, cfg.num_envs, cfg.batch_size, 1)
    env_steps = buf.mean_age(buf.capacity) * cfg.num_envs
    shape = run_shape(cfg)
    return env_steps, env_steps * shape.updates_per_env_step


def context_section(runs: dict, games) -> list[str]:
    """The context experiment's question: burn-in minus stored (training return, 95%
    bootstrap interval over seeds), the wall of each, and how stale the stored contexts were."""
    lines = [
        "Context (stored activations against a burn-in of 10 steps): difference of mean training returns, burn-in "
        "minus stored, with a 95% percentile-bootstrap interval over seeds; the wall of each run; and the mean age "
        "of a sampled stored context with the replay full (a sampled transition is uniform over the replay, so its "
        "context was written that long before the update that reads it).",
        "",
        "| game | stored | burn-in | difference [95% CI] | verdict | wall stored / burn-in | stored context's age |",
        "|---|---|---|---|---|---|---|",
    ]
    ages, waiting = set(), []
    for g in games:
        stored, burn = runs.get((g, "ad")), runs.get((g, "ad-burnin"))
        if not (stored and stored.done and burn and burn.done):
            waiting.append(g)
            continue
        a, b = train_return(stored), train_return(burn)
        d = difference(b, a)
        env_steps, updates = stored_context_age(stored.config)
        ages.add(round(updates))
        lines.append(
            f"| {_title(g)} | {_fmt(np.mean(a))} | {_fmt(np.mean(b))} | {_fmt(d.diff)} [{_fmt(d.lo)}, {_fmt(d.hi)}] "
            f"| {d.verdict()} | {_minutes(stored.wall_seconds)} / {_minutes(burn.wall_seconds)} "
            f"| {env_steps:,.0f} env steps, {updates:,.0f} updates |"
        )
    if len(ages) == 1:
        lines += [
            "",
            "The stored contexts are as old on every game here (one preset, one replay size), so age alone cannot "
            "say whether staleness predicts the gap; how far the stored contexts have drifted from the current "
            "network's can (below), and a sweep over `buffer_size` (or `train_every`) would.",
        ]
    if waiting:
        lines += ["", "Waiting for runs: " + "; ".join(f"{g} (ad, ad-burnin)" for g in waiting) + "."]
    return lines + [""] + staleness_section(runs, games)


def _per_cell(values) -> str:
    return " / ".join(f"{v:.2f}" for v in values)


def staleness_section(runs: dict, games) -> list[str]:
    """The stored runs' contexts against the current network's (``staleness.json``, written by
    :mod:`experiments.staleness` as a run finishes): mean over seeds of each run's windows."""
    measured = [(g, runs[(g, "ad")].staleness) for g in games if runs.get((g, "ad")) and runs[(g, "ad")].staleness]
    if not measured:
        return []
    ref, burn = measured[0][1]["reference_steps"], measured[0][1]["burn_in_steps"]
    lines = [
        f"How stale the stored contexts are, measured (`python -m experiments.staleness RUN_DIR`, on the stored "
        f"run's final replay and parameters, {measured[0][1]['windows']} windows per seed drawn as the learner "
        f"draws them): each sampled context against a {ref}-step burn-in of the current network (the reference), "
        "as the relative distance ||h - h_ref|| / ||h_ref|| per cell (cell 0 first; the median over the "
        f"windows), for the stored context and for the {burn}-step burn-in that `context=burn_in` uses instead; "
        f"`half` is a {ref // 2}-step burn-in against the reference (near 0: the reference has forgotten its zero "
        "start). Greedy: how often the acting head's action at s_t is the reference's. Newest / oldest: the "
        "stored distance (its median, the mean over cells) in the newest and oldest quarter of the replay, with "
        "their mean ages in updates. Means over seeds.",
        "",
        "| game | stored | burn-in | half | greedy stored / burn-in | stored: newest / oldest quarter |",
        "|---|---|---|---|---|---|",
    ]
    for g, st in measured:
        rs = st["runs"]

        def mean(key, rs=rs):
            return np.mean([r[key] for r in rs], axis=0)

        def quarter(i, rs=rs):
            return np.mean([np.mean(r["by_age"][i]["stored"]) for r in rs]), np.mean(
                [r["by_age"][i]["age_updates"] for r in rs]
            )

        (new_d, new_age), (old_d, old_age) = quarter(0), quarter(-1)
        lines.append(
            f"| {_title(g)} | {_per_cell(mean('stored'))} | {_per_cell(mean('burn_in'))} | {_per_cell(mean('half'))} "
            f"| {mean('agree_stored'):.1%} / {mean('agree_burn_in'):.1%} "
            f"| {new_d:.2f} ({new_age:,.0f} updates) / {old_d:.2f} ({old_age:,.0f}) |"
        )
    return lines + [""]


# python -m benchmarks.host_env's results: the host env's speed, measured in one sitting
HOST_ENV_RESULTS = Path(__file__).resolve().parent.parent / "benchmarks" / "results"


def latest_host_env(results: Path = HOST_ENV_RESULTS) -> dict | None:
    """The newest ``*-host-env.json`` of :mod:`benchmarks.host_env` (its name starts with
    the date; a ``--quick`` one times nothing and is passed over), or None."""
    found = sorted(p for p in results.glob("*-host-env.json") if not p.name.endswith("-quick-host-env.json"))
    return json.loads(found[-1].read_text()) | {"file": found[-1].name} if found else None


def numpy_section(runs: dict, games, variant: str = "lf", speed: dict | None = None) -> list[str]:
    """gymnax's game against the original numpy MinAtar's, run for run: the difference of
    mean training returns (numpy minus gymnax) with its 95% bootstrap interval over seeds,
    and the speed of the two from one sitting of ``benchmarks.host_env`` (the runs' own
    walls come from different sittings and loads, so they are not set side by side)."""
    rows, waiting = [], []
    for g in (g for g in games if not g.endswith(NUMPY_SUFFIX)):
        jx, nx = runs.get((g, variant)), runs.get((g + NUMPY_SUFFIX, variant))
        if not (jx and jx.done and nx and nx.done):
            waiting.append(f"{g}-{variant} and {g}{NUMPY_SUFFIX}-{variant}")
            continue
        d = difference(train_return(nx), train_return(jx))
        alike = "yes" if d.lo <= 0 <= d.hi else ("numpy higher" if d.lo > 0 else "gymnax higher")
        rows.append(
            f"| {_title(g)} | {_cell(jx)} | {_cell(nx)} | {_fmt(d.diff)} [{_fmt(d.lo)}, {_fmt(d.hi)}] | {alike} |"
        )
    lines = [
        "gymnax against the original (the same agent, preset, seeds and steps): difference of mean training "
        "returns, numpy minus gymnax, with a 95% percentile-bootstrap interval over seeds; the two are alike at "
        "this budget where the interval holds 0.",
        "",
    ]
    if rows:
        lines += [
            "| game | gymnax: train / eval | numpy: train / eval | difference [95% CI] | alike? |",
            "|---|---|---|---|---|",
        ]
        lines += rows + [""]
    if waiting:
        lines += ["Waiting for runs: " + "; ".join(waiting) + ".", ""]
    if speed is None:
        lines.append("Speed: not measured yet (`python -m benchmarks.host_env`, alone on the machine).")
    else:
        lines += [
            f"Speed, one sitting (`python -m benchmarks.host_env`, `benchmarks/results/{speed['file']}`, "
            f"{speed['meta']['date']}; env steps/s of all seeds, training the median of alternating rounds):",
            "",
            "| env | training | acting alone (no updates) | the env alone (random actions) |",
            "|---|---|---|---|",
        ]
        for r in speed["rows"]:
            lines.append(
                f"| `{r['env']}` | {r['train_env_steps_per_s']:,.0f} | {r['acting_env_steps_per_s']:,.0f} "
                f"| {r['env_alone_env_steps_per_s']:,.0f} |"
            )
        lines.append("")
        for what, key in (("training", "train"), ("acting", "acting"), ("the env alone", "env_alone")):
            lines.append(f"- numpy over gymnax, {what}: {speed['ratios'][key]:.2f}x")
    return lines + [""]


def write_report(root: Path = DEFAULT_ROOT, md_path: Path | None = None) -> Path:
    root = Path(root)
    if md_path is None:
        md_path = root.parent / "RESULTS.md" if root.resolve() == DEFAULT_ROOT else root / "RESULTS.md"
    md_path = Path(md_path)
    body = [
        "# Experiment results",
        "",
        f"Generated by `python -m experiments.report` from the runs under `{root.name}/runs/`; do not edit by hand.",
        "",
        "Protocol: " + PROTOCOL,
        "",
    ]
    for budget in BUDGETS:
        for name, exp in EXPERIMENTS.items():
            runs = load_experiment(root, name, budget)
            if not any(runs.values()):
                continue
            figs = []
            png = root / f"{name}-{budget}.png"
            title = f"{name} ({budget} budget): training return"
            if plot_curves(runs, exp.games, exp.variants, png, title, exp.learner):
                figs.append(os.path.relpath(png, md_path.parent))
            if exp.per_cell_games:
                pc = root / f"{name}-{budget}-per-cell.png"
                what = f"{exp.heads[0]}: each cell alone and means of cells 0..i"
                if plot_per_cell(runs, exp.per_cell_games, exp.heads[0], pc, what):
                    figs.append(os.path.relpath(pc, md_path.parent))
            for v in exp.heads if exp.eval_points else ():
                pa = root / f"{name}-{budget}-heads-{v}.png"
                what = f"{v}: every head along the run (each cell alone, means of cells 0..i)"
                if plot_heads_along(runs, exp.per_cell_games, v, pa, what):
                    figs.append(os.path.relpath(pa, md_path.parent))
            body += experiment_section(root, name, budget, figs)
            if exp.claims:
                body += claims_section(runs, exp.games, exp.heads)
            if name == "context":
                body += context_section(runs, exp.games)
            if exp.beside:
                body += beside_section(root, name, budget, runs)
            if name == "numpy-minatar":
                body += numpy_section(runs, exp.games, speed=latest_host_env())
    if len(body) == 6:  # the header only: no experiment has a run yet
        body += [
            "No experiment has run on this protocol yet (`python -m experiments.run NAME budget=cpu`). The runs of the",
            "earlier protocol are in `results/v1/RESULTS.md`; the diagnostic sweeps in `SWEEPS.md` and `FINDINGS.md`.",
            "",
        ]
    md_path.write_text("\n".join(body))
    print(f"experiments: wrote {md_path}", flush=True)
    return md_path


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if wants_help(argv):
        print(__doc__)
        return 0
    root = DEFAULT_ROOT
    for a in argv:
        if not a.startswith("root="):
            print(f"error: unknown argument {a!r}; accepted: root=DIR", file=sys.stderr)
            return 2
        root = Path(a.split("=", 1)[1])
    write_report(root)
    return 0


if __name__ == "__main__":
    sys.exit(main())
