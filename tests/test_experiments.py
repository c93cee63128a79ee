"""Experiments: aggregation against hand values, definitions, and each
experiment run end to end at the tiny budget (CSVs, figures, table rows,
resume after an interruption)."""

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from experiments import report, staleness
from experiments import run as exprun
from experiments.aggregate import aggregate, bootstrap_ci, cell_heads, curve_mean_se, iqm, learning_curves, mean_se
from experiments.definitions import RunSpec, run_overrides, runs_of
from lfjax.config import make_config
from tests.helpers import cli_env

# ---------------------------------------------------------------------------
# Aggregation, by hand
# ---------------------------------------------------------------------------


def test_mean_and_standard_error_by_hand():
    m, se = mean_se([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5
    # sample sd = sqrt(((1.5^2 + 0.5^2) * 2) / 3) = sqrt(5/3); se = sd / 2
    assert math.isclose(se, math.sqrt(5 / 3) / 2)
    assert math.isnan(mean_se([7.0])[1])


def test_cell_heads_in_cell_order():
    heads = ["act", "cell10", "cell2", "mean0-1", "cell0", "cell9", "greedy"]
    assert cell_heads(heads) == ["cell0", "cell2", "cell9", "cell10"]  # as strings cell10 sorts before cell2
    assert cell_heads({"act": 1.0}) == []


def test_iqm_by_hand():
    # n = 8: drop two from each end -> mean(3, 4, 5, 6)
    assert iqm([100.0, 1, 2, 3, 4, 5, 6, 7]) == 4.5
    # n = 5: floor(5/4) = 1 from each end -> mean(2, 3, 4)
    assert iqm([1.0, 2, 3, 4, 50]) == 3.0
    assert iqm([1.0, 2.0, 9.0]) == 4.0  # n < 4: nothing trimmed


def test_bootstrap_ci_by_hand():
    # Resampling [0, 1] twice: means 0 (p=1/4), 0.5 (1/2), 1 (1/4); the 10th and
    # 90th percentiles of that distribution are 0 and 1.
    assert bootstrap_ci([0.0, 1.0], statistic=np.mean, confidence=0.8) == (0.0, 1.0)
    # the 50% interval of the same distribution: [0.5, 0.5] would need 25th and 75th pct == 0.5
    lo, hi = bootstrap_ci([0.0, 1.0], statistic=np.mean, confidence=0.4, n_resamples=4000)
    assert (lo, hi) == (0.5, 0.5)
    assert bootstrap_ci([3.0, 3.0, 3.0]) == (3.0, 3.0)
    x = [1.0, 4.0, 2.0, 8.0, 5.0, 7.0]
    assert bootstrap_ci(x, seed=1) == bootstrap_ci(x, seed=1)
    a = aggregate(x)
    assert a.iqm_lo <= a.iqm <= a.iqm_hi and a.n == 6


def test_learning_curves_carry_the_last_return_forward():
    rows = [
        dict(seed=0, env_steps=10, return_mean="nan"),
        dict(seed=1, env_steps=10, return_mean="2.0"),
        dict(seed=0, env_steps=20, return_mean="1.0"),
        dict(seed=1, env_steps=20, return_mean="nan"),
    ]
    steps, c = learning_curves(rows, 2)
    np.testing.assert_array_equal(steps, [10, 20])
    np.testing.assert_array_equal(c, [[np.nan, 1.0], [2.0, 2.0]])
    mean, se = curve_mean_se(c)
    np.testing.assert_allclose(mean, [2.0, 1.5])
    np.testing.assert_allclose(se, [0.0, 0.5])  # sd of (1, 2) = sqrt(0.5); / sqrt(2)


# ---------------------------------------------------------------------------
# Definitions
# ---------------------------------------------------------------------------


def _params(over: dict) -> int:
    from lfjax.agents.accounting import lf_accounting
    from lfjax.envs import make_env

    env = make_env(over["env"])
    return lf_accounting(make_config(over), env.obs_dim, env.num_actions).num_params


def test_definitions_cover_the_paper_grid():
    assert len(runs_of("minatar", "cpu")) == 5 * 4
    assert {s.game for s in runs_of("ablations", "cpu")} == {"seaquest", "asterix"}
    assert {s.game for s in runs_of("classic", "cpu")} == {"cartpole", "acrobot", "mountain_car", "lunar_lander"}
    cpu = run_overrides(RunSpec("breakout", "lf", "cpu"))
    assert cpu["total_steps"] >= 1_000_000 and cpu["num_seeds"] >= 3
    pap = run_overrides(RunSpec("seaquest", "ad", "paper"))
    assert (pap["total_steps"], pap["num_seeds"], pap["preset"]) == (5_000_000, 10, "paper")
    assert run_overrides(RunSpec("seaquest", "lf-nofwd", "cpu"))["forward_connections"] is False
    # the ablations: 5 seeds (their own runs at the cpu budget), 5 evaluations along each
    abl = {(s.game, s.variant): s for s in runs_of("ablations", "cpu")}
    assert abl[("seaquest", "lf")].name == "seaquest-lf-5seeds"
    over = run_overrides(abl[("seaquest", "lf")])
    assert (over["num_seeds"], over["eval_every"]) == (5, 200_000)
    assert runs_of("ablations", "paper")[0].name == "seaquest-lf"  # 10 seeds already: shared with minatar
    # the same ablations on the replay-free learner: its 10M steps, 5 seeds, 5 evaluations
    pqn = {(s.game, s.variant): s for s in runs_of("ablations-pqn", "cpu")}
    assert len(pqn) == 12 and pqn[("asterix", "lf-pqn-nofwd")].name == "asterix-lf-pqn-nofwd-5seeds"
    over = run_overrides(pqn[("asterix", "lf-pqn-nofwd")])
    assert (over["learner"], over["forward_connections"], over["num_seeds"]) == ("pqn", False, 5)
    assert (over["total_steps"], over["eval_every"]) == (10_000_000, 2_000_000)
    # AD's at the paper's 5M (Experiment.steps_scale): runs of their own, named by their steps
    assert pqn[("asterix", "ad-pqn-nofwd")].name == "asterix-ad-pqn-nofwd-5seeds-5M"
    over = run_overrides(pqn[("asterix", "ad-pqn-nofwd")])
    assert (over["agent"], over["total_steps"], over["eval_every"]) == ("ad", 5_000_000, 1_000_000)
    assert run_overrides(RunSpec("asterix", "ad-pqn", "cpu"))["total_steps"] == 10_000_000  # the pqn experiment's
    assert {s.steps for s in runs_of("pqn", "cpu")} == {0}
    # one cell as wide as gives the stack's parameter count, to the nearest width
    for spec in (
        abl[("seaquest", "lf-single")],
        abl[("asterix", "ad-single")],
        RunSpec("asterix", "lf-single", "paper"),
        pqn[("seaquest", "lf-pqn-single")],
    ):
        single = run_overrides(spec)
        stack = run_overrides(RunSpec(spec.game, spec.variant.replace("-single", ""), spec.budget, spec.seeds))
        (w,) = single["layers"]
        layers = make_config(stack).layers
        assert len(layers) == 3 and w > layers[0]
        gap = {d: abs(_params(dict(single, layers=(w + d,))) - _params(stack)) for d in (-1, 0, 1)}
        assert gap[0] <= min(gap[-1], gap[1]) and gap[0] < 0.01 * _params(stack), (spec, gap)
    with pytest.raises(ValueError, match="agents=nope"):
        runs_of("classic", "cpu", variants=("nope",))


def test_bad_arguments_are_one_line_errors(capsys):
    assert exprun.main(["nosuch"]) == 2
    assert exprun.main(["classic", "budget=huge"]) == 2
    assert exprun.main(["classic", "games=pong"]) == 2
    assert exprun.main(["classic", "time_limit=soon"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("error: ") for line in err)
    assert "budget='huge'; accepted: cpu, paper, tiny" in err[1]
    assert "time_limit='soon': expected seconds or a duration such as 90s, 45m, 2h" in err[3]


def test_durations_by_hand():
    from lfjax.config import ConfigError, parse_duration

    assert [parse_duration("t", v) for v in ("90", "90s", "1.5m", "2h", " 45M ")] == [90, 90, 90, 7200, 2700]
    for bad in ("0", "-5m", "inf", "h", "", "2d"):
        with pytest.raises(ConfigError, match="time_limit="):
            parse_duration("time_limit", bad)


def test_stop_after_ends_the_process_as_kill_term_does():
    import signal
    import time

    from lfjax.run import graceful_stop_signals, stop_after

    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        graceful_stop_signals()
        fired = stop_after(0.2)
        t0 = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            time.sleep(30)
        assert fired.is_set() and 0.15 < time.monotonic() - t0 < 10
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])


# ---------------------------------------------------------------------------
# End to end at the tiny budget
# ---------------------------------------------------------------------------

SUBSETS = {  # slices of the experiments (CI time; every env and agent has its own smoke test elsewhere)
    "classic": ["games=cartpole", "agents=lf,dqn"],
    "minatar": ["games=breakout", "agents=lf,dqn_minatar"],
    "ablations": ["games=asterix", "agents=ad"],  # 5 seeds, evaluated along the run
}


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("experiments")
    for name, extra in SUBSETS.items():
        assert exprun.main([name, "budget=tiny", f"root={root}", "progress=false", *extra]) == 0
    return root


@pytest.mark.parametrize("name", list(SUBSETS))
def test_tiny_experiment_writes_csvs_figure_and_table(tiny_root, name):
    args = dict(a.split("=") for a in SUBSETS[name])
    specs = runs_of(
        name,
        "tiny",
        args["games"].split(",") if "games" in args else None,
        args["agents"].split(",") if "agents" in args else None,
    )
    md = (tiny_root / "RESULTS.md").read_text()
    assert f"## {name}, budget `tiny`" in md
    for s in specs:
        d = exprun.run_dir(tiny_root, s)
        with open(d / "metrics.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        n = s.seeds or 2  # the ablations: at least 5
        assert {int(r["seed"]) for r in rows} == set(range(n))
        summary = json.loads((d / "summary.json").read_text())
        assert len(summary["final_return"]) == n
        # the ablations evaluate every head along the run: 5 points, the last the final evaluation
        assert (d / "evals.csv").is_file() == bool(s.eval_points)
        assert not (d / "checkpoint" / "state.msgpack").exists()  # finished: no replay kept
        # ... once a stored-context run's contexts were measured against its current network's
        cfg = make_config(json.loads((d / "config.json").read_text()))
        assert (d / "staleness.json").is_file() == (staleness.why_not_measurable(cfg) is None)
        assert f"| {s.name} | {n} |" in md  # a detailed table row with measured numbers
    assert (tiny_root / f"{name}-tiny.png").stat().st_size > 1000
    if name == "minatar":
        assert (tiny_root / "minatar-tiny-per-cell.png").is_file()
    if name == "ablations":
        assert (tiny_root / "ablations-tiny-heads-ad.png").stat().st_size > 1000
        assert "ablations-tiny-heads-ad.png" in md
        assert "| asterix-ad-5seeds | " in md.split("Final evaluation of every head", 1)[1]  # its heads' table
    assert "Still missing at budget `tiny`" in md  # the slices leave runs out, and the table says so


def test_finished_runs_are_skipped(tiny_root, capsys):
    before = {p: p.stat().st_mtime_ns for p in tiny_root.glob("runs/tiny/*/summary.json")}
    assert exprun.main(["classic", "budget=tiny", f"root={tiny_root}", "progress=false", *SUBSETS["classic"]]) == 0
    assert capsys.readouterr().out.count("done, skipped") == 2
    assert {p: p.stat().st_mtime_ns for p in tiny_root.glob("runs/tiny/*/summary.json")} == before


def test_a_time_limit_ends_the_command_and_the_same_command_then_finishes(tiny_root, tmp_path, capsys):
    """time_limit: the command ends as kill -TERM ends it (exit 130, the run not done) and says
    why; the same command without it then finishes the run to the uninterrupted run's numbers."""
    import signal

    argv = ["classic", "budget=tiny", f"root={tmp_path}", "progress=false", "games=cartpole", "agents=lf"]
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        assert exprun.main([*argv, "time_limit=1s"]) == 130  # a tiny run compiles for longer than 1 s
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    assert "experiments: time_limit=1s reached; rerun the same command to continue" in capsys.readouterr().err
    d = exprun.run_dir(tmp_path, RunSpec("cartpole", "lf", "tiny"))
    assert exprun.run_status(d) != "done"
    assert exprun.main(argv) == 0
    ref = exprun.run_dir(tiny_root, RunSpec("cartpole", "lf", "tiny"))
    assert (d / "metrics.csv").read_text() == (ref / "metrics.csv").read_text()


def test_interrupted_sweep_resumes_to_the_same_result(tiny_root, tmp_path, monkeypatch):
    """Ctrl-C inside a run, then the same command: the run resumes from its
    checkpoint and ends exactly where the uninterrupted run (tiny_root) did."""
    from lfjax import run as lfrun

    calls = {"n": 0}
    real_write = lfrun.MetricsWriter.write

    def write_then_interrupt(self, m, seeds):
        calls["n"] += 1
        if calls["n"] == 40:
            raise KeyboardInterrupt
        real_write(self, m, seeds)

    argv = ["classic", "budget=tiny", f"root={tmp_path}", "progress=false", "games=cartpole", "agents=lf"]
    monkeypatch.setattr(lfrun.MetricsWriter, "write", write_then_interrupt)
    assert exprun.main(argv) == 130
    d = exprun.run_dir(tmp_path, RunSpec("cartpole", "lf", "tiny"))
    assert exprun.run_status(d) == "partial"
    monkeypatch.setattr(lfrun.MetricsWriter, "write", real_write)
    # meanwhile the preset moved to another layer_update (same numbers, another
    # optimiser-state layout): the run resumes with the layout it started with
    started_with = json.loads((d / "config.json").read_text())["layer_update"]
    other = "vmap" if started_with == "fused" else "fused"  # the optimiser state's layout differs
    real_overrides = exprun.run_overrides
    monkeypatch.setattr(exprun, "run_overrides", lambda s, **kw: dict(real_overrides(s, **kw), layer_update=other))
    assert exprun.main(argv) == 0
    ref = exprun.run_dir(tiny_root, RunSpec("cartpole", "lf", "tiny"))
    assert (d / "metrics.csv").read_text() == (ref / "metrics.csv").read_text()
    got, want = (json.loads((p / "summary.json").read_text()) for p in (d, ref))
    assert got["final_return"] == want["final_return"]
    sittings = json.loads((d / "sittings.json").read_text())
    assert [s["finished"] for s in sittings] == [False, True]


def test_a_changed_definition_is_refused(tiny_root, tmp_path, capsys):
    import shutil

    src = exprun.run_dir(tiny_root, RunSpec("cartpole", "dqn", "tiny"))
    dst = exprun.run_dir(tmp_path, RunSpec("cartpole", "dqn", "tiny"))
    shutil.copytree(src, dst)
    cfg = json.loads((dst / "config.json").read_text())
    cfg["lr"] = 0.5
    (dst / "config.json").write_text(json.dumps(cfg))
    assert exprun.main(["classic", "budget=tiny", f"root={tmp_path}", "games=cartpole", "agents=dqn"]) == 2
    assert "holds a run of another config" in capsys.readouterr().err


def test_report_compares_at_the_same_step_count(tiny_root):
    md = (tiny_root / "RESULTS.md").read_text()
    # the paper has no value read at 3k steps: its columns stay empty rather than show the 5M numbers
    row = next(line for line in md.splitlines() if line.startswith("| Breakout | 3k |"))
    assert row.endswith("| - | - | - |") and "~28" not in row
    assert "train / eval" in md  # both metrics, named
    assert report.write_report(tiny_root) == tiny_root / "RESULTS.md"


def test_paper_values_are_read_at_the_budget_step_counts():
    from experiments import paper

    assert paper.reference("asterix", 1_000_000).ad == 12.0  # not the 5M value (22)
    assert paper.reference("asterix", 5_000_000).ad == 22.0
    assert paper.target("breakout", 1_000_000, "lf") == 10.0
    assert paper.target("breakout", 1_000_000, "dqn_minatar") == 9.0  # the MinAtar DQN's
    assert paper.target("cartpole", 200_000, "ad") == 450.0
    assert paper.reference("breakout", 3_000) is None
    for (task, steps), ref in paper.AT_STEPS.items():
        assert ref.source, (task, steps)


def test_pqn_experiment_runs_at_pqns_budget_beside_the_papers_full_budget(tiny_root, tmp_path):
    """learner=pqn's runs take PQN's steps (10M MinAtar, 500k classic) and are set beside the
    paper's replay curves at its full budget (5M, 1M), not at their own step count."""
    import shutil

    from experiments import paper

    over = run_overrides(runs_of("pqn", "cpu", games=["asterix"], variants=["ad-pqn"])[0])
    assert (over["learner"], over["agent"], over["total_steps"]) == ("pqn", "ad", 10_000_000)
    cfg = make_config(over)
    assert (cfg.num_envs, cfg.rollout_steps, cfg.optimizer) == (128, 32, "radam")  # PQN's, not the preset's
    assert run_overrides(runs_of("pqn-classic", "cpu", games=["acrobot"])[0])["total_steps"] == 500_000
    from experiments.definitions import EXPERIMENTS

    # an experiment's learner is its variants' one, and each has exactly one
    assert {n: e.learner for n, e in EXPERIMENTS.items() if e.learner == "pqn"} == dict(
        pqn="pqn", **{"pqn-classic": "pqn", "ablations-pqn": "pqn"}
    )
    assert EXPERIMENTS["classic"].learner == "replay"
    assert paper.target("asterix", 10_000_000, "ad", "pqn") == 22.0  # the paper's AD at 5M
    assert paper.target("asterix", 10_000_000, "dqn", "pqn") is None
    assert paper.reference_for("breakout", 10_000_000, "pqn").ad == 28.0
    # the report: a finished run filed as pqn-classic's (the tiny cartpole-lf run, relabelled)
    src = exprun.run_dir(tiny_root, RunSpec("cartpole", "lf", "tiny"))
    dst = exprun.run_dir(tmp_path, RunSpec("cartpole", "lf-pqn", "tiny"))
    shutil.copytree(src, dst)
    config = json.loads((dst / "config.json").read_text())
    (dst / "config.json").write_text(json.dumps(dict(config, learner="pqn")))
    lines = report.experiment_section(tmp_path, "pqn-classic", "tiny", [])
    assert "| game | steps | lf-pqn | ad-pqn | dqn-pqn | paper AD (full budget) | paper DQN (full budget) |" in lines
    assert next(x for x in lines if x.startswith("| CartPole | 3k |")).endswith("| ~500 | - |")
    assert "| 450: " in next(x for x in lines if x.startswith("| cartpole-lf-pqn |"))
    # beside it, the replay learner's run of the same game and agent; none yet: no table
    assert (
        report.beside_section(tmp_path, "pqn-classic", "tiny", report.load_experiment(tmp_path, "pqn-classic", "tiny"))
        == []
    )
    shutil.copytree(src, exprun.run_dir(tmp_path, RunSpec("cartpole", "lf", "tiny")))
    beside = report.beside_section(
        tmp_path, "pqn-classic", "tiny", report.load_experiment(tmp_path, "pqn-classic", "tiny")
    )
    assert beside[0].startswith("Beside the replay learner (experiment `classic`")
    (row,) = [x for x in beside if x.startswith("| CartPole |")]  # lf only: ad and dqn have no pqn run
    assert row.startswith("| CartPole | lf | ") and row.count(" / ") == 2  # train / eval of each learner


def test_train_return_of_a_run_without_it_comes_from_its_metrics(tmp_path):
    """Runs that predate the metric get it from metrics.csv, exactly as lfjax.run computes it."""
    rows = []
    for chunk in range(20):
        for seed in range(2):
            rows.append(dict(seed=seed, env_steps=(chunk + 1) * 100, episodes=seed + 1, return_mean=chunk + seed))
    rec = report.RunRecord("x", "cpu", "breakout", "lf", dict(num_seeds=2), rows=rows)
    # the last 5% of 20 chunks is the last chunk: chunk 19's mean per seed
    assert report.train_return(rec) == [19.0, 20.0]


def test_a_diverged_run_is_recorded_and_not_rerun(tmp_path, monkeypatch, capsys):
    from lfjax import run as lfrun

    def diverge(m, params, step, labels):
        raise lfrun.Diverged(f"diverged at env step {step}: non-finite loss or parameters in seed(s) [1]")

    argv = ["classic", "budget=tiny", f"root={tmp_path}", "progress=false", "games=acrobot", "agents=dqn"]
    monkeypatch.setattr(lfrun, "check_finite", diverge)
    assert exprun.main(argv) == 3
    d = exprun.run_dir(tmp_path, RunSpec("acrobot", "dqn", "tiny"))
    assert exprun.run_status(d) == "diverged"
    assert not (d / "checkpoint" / "state.msgpack").exists()
    monkeypatch.undo()
    assert exprun.main(argv) == 0
    assert "diverged before" in capsys.readouterr().out
    md = (tmp_path / "RESULTS.md").read_text()
    assert "| Acrobot | 3k | missing | missing | diverged |" in md
    assert "- acrobot-dqn: diverged at env step" in md


def test_a_diagnostic_sweep_runs_skips_and_reports(tmp_path, monkeypatch, capsys):
    from experiments import sweeps

    tiny = sweeps.Sweep(
        "tinysweep",
        "does the sweep driver work?",
        dict(
            env="cartpole",
            total_steps=2000,
            num_seeds=2,
            layers=(8, 6),
            num_envs=4,
            batch_size=16,
            buffer_size=1000,
            learning_starts=400,
            eval_episodes=2,
            eval_max_steps=100,
        ),
        {"a": dict(), "b": dict(lr=1e-3), "one": dict(num_seeds=1)},
    )
    monkeypatch.setattr(sweeps, "ROOT", tmp_path / "results")
    monkeypatch.setattr(sweeps, "MD", tmp_path / "SWEEPS.md")
    monkeypatch.setitem(sweeps.SWEEPS, "tinysweep", tiny)
    assert sweeps.main(["tinysweep"]) == 0
    summary = json.loads((tmp_path / "results" / "tinysweep" / "b" / "summary.json").read_text())
    assert summary["agent"] == "lf" and len(summary["train_return"]) == 2
    per_cell = " / ".join(f"{np.mean(summary['eval_return_per_head'][c]):.2f}" for c in ("cell0", "cell1"))
    cfg = json.loads((tmp_path / "results" / "tinysweep" / "b" / "config.json").read_text())
    assert cfg["lr"] == 1e-3 and cfg["layers"] == [8, 6]
    md = (tmp_path / "SWEEPS.md").read_text()
    assert "| a | `` |" in md and "| b | `lr=0.001` |" in md and md.count("| done |") == 3
    assert f"| {per_cell} |" in md  # b's two cells, each alone
    # a run with its own seed count is read with it: its curve and last Q are its metrics'
    one = tmp_path / "results" / "tinysweep" / "one"
    rows = [r for r in csv.DictReader(open(one / "metrics.csv"))]
    assert {r["seed"] for r in rows} == {"0"}
    q_last = " / ".join(f"{float(rows[-1][k]):.2f}" for k in sorted(rows[-1]) if k.startswith("q_mean_cell"))
    curve = " / ".join(sweeps._curve(one, 1, sweeps._points(tiny)))
    assert f"| one | `num_seeds=1` | {curve} |" in md and f"| {q_last} |" in md and "-" not in curve
    capsys.readouterr()
    assert sweeps.main(["tinysweep", "a"]) == 0  # done: skipped, not rerun
    assert "tinysweep/a: done" in capsys.readouterr().out
    assert sweeps.main(["tinysweep", "nope"]) == 2


def test_a_sweeps_runs_against_its_reference_run_by_hand(tmp_path, monkeypatch):
    from experiments import sweeps

    def put(path, train, cells):
        path.mkdir(parents=True)
        heads = {f"cell{i}": c for i, c in enumerate(cells)} | {"act": train}
        (path / "summary.json").write_text(json.dumps(dict(train_return=train, eval_return_per_head=heads)))

    monkeypatch.setattr(sweeps, "ROOT", tmp_path)
    sweep = sweeps.Sweep("s", "?", dict(total_steps=100), {"up": dict(lr=1.0), "todo": dict(lr=2.0)}, against="ref")
    put(tmp_path / "ref", [1.0, 1.0, 1.0], [[2.0, 2.0, 2.0], [1.0, 1.0, 1.0]])
    put(tmp_path / "s" / "up", [4.0, 4.0, 4.0], [[3.0, 4.0, 5.0], [5.0, 6.0, 7.0]])
    md = "\n".join(sweeps.against_section(sweep))
    # constant differences: the interval is the difference itself
    assert "train 1.00; final eval per cell 2.00 / 1.00; its top cell vs cell0 -1.00 [-1.00, -1.00]" in md
    assert "| run | train | cell0 | cell1 | top cell vs cell0, within the run |" in md
    # up minus ref: train +3; cell0 +2 (its seeds spread, so a real interval); cell1 +5; within up: cell1 - cell0 = +2
    row = next(line for line in md.splitlines() if line.startswith("| up |"))
    train, cell0, cell1, within = (c.strip() for c in row.split("|")[2:6])
    assert train == "+3.00 [3.00, 3.00]" and cell1.startswith("+5.00 [") and within == "+2.00 [2.00, 2.00]"
    assert cell0.startswith("+2.00 [") and cell0 != "+2.00 [2.00, 2.00]"
    assert "| todo |" not in md  # not finished: no row
    # a run of three cells: its own top cell (cell2) against its cell0, its cell2 no column of the reference's
    put(tmp_path / "s" / "todo", [1.0, 1.0, 1.0], [[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [4.0, 4.0, 4.0]])
    row = next(line for line in sweeps.against_section(sweep) if line.startswith("| todo |"))
    assert row.endswith("| +3.00 [3.00, 3.00] |") and row.count("|") == 6
    (tmp_path / "ref" / "summary.json").unlink()
    assert sweeps.against_section(sweep)[0] == "Against `ref`: not finished, no comparison."


def test_a_sweeps_curve_ends_at_the_runs_rounded_end_with_the_summarys_window(tmp_path):
    from experiments import sweeps
    from lfjax.io.store import train_returns

    # 2,080 steps asked, rounded down to 20 chunks of 100: the last point reads the last chunk,
    # each point over the summary's window (ceil(5% of 20 chunks) = 1 chunk, not 2 of a rounded-up 21)
    (tmp_path / "config.json").write_text(json.dumps(dict(total_steps=2080)))
    rows = ["seed,env_steps,episodes,return_mean"]
    rows += [f"0,{100 * (i + 1)},1,{float(i)}" for i in range(20)]
    (tmp_path / "metrics.csv").write_text("\n".join(rows) + "\n")
    curve = sweeps._curve(tmp_path, 1, (1000, 2080))
    assert curve == ["9.00", "19.00"] and float(curve[-1]) == train_returns(tmp_path / "metrics.csv", 1)[0]


def test_difference_and_its_verdict_by_hand():
    from experiments.aggregate import difference

    assert difference([1.0, 1.0, 1.0], [0.0, 0.0, 0.0]) == (1.0, 1.0, 1.0)
    d = difference([10.0, 11.0, 12.0, 13.0, 14.0], [0.0, 1.0, 2.0, 3.0, 4.0])
    assert d.diff == 10.0 and 8.0 <= d.lo < 10.0 < d.hi <= 12.0 and d.verdict() == "supported"
    assert difference([0.0, 1.0, 2.0], [10.0, 11.0, 12.0]).verdict() == "not supported"
    assert difference([1.0, 2.0, 3.0, 4.0, 5.0], [0.0, 1.0, 2.0, 3.0, 4.0]).verdict() == "inconclusive at this budget"
    assert difference([float("nan")] * 3, [1.0, 2.0, 3.0]).verdict() == "no returns to compare"


def test_a_missing_runs_estimate_reads_its_own_games_runs_of_the_agent_first_and_names_them():
    rates = {("asterix", "ad-pqn"): 8000.0, ("seaquest", "ad-pqn"): 4000.0, ("seaquest", "lf-pqn"): 20000.0}
    # this game's finished runs of the same agent and learner, not the variant's on another game
    eta = report._eta(rates, "seaquest", "ad-pqn-nofwd", 4000.0 * 600)
    assert eta == "; ~10 min more at the rate of seaquest's finished ad pqn runs (ad-pqn): 4,000 env steps/s"
    # none on this game: the variant's own on the other games, said as such; two of them give a range
    eta = report._eta(rates, "breakout", "ad-pqn", 4000.0 * 600)
    want = "; ~5-10 min more at ad-pqn's rate on asterix, seaquest (no ad pqn run on breakout yet): 4,000-8,000"
    assert eta == want + " env steps/s"
    assert report._eta(rates, "freeway", "lf-pqn-single", 1e6) == ""  # nothing to go by: no estimate


def test_claims_get_a_verdict_from_the_runs_they_compare():
    def rec(variant, train, heads=None):
        r = report.RunRecord(variant, "cpu", "seaquest", variant, dict(num_seeds=len(train)))
        r.summary = dict(train_return=train, eval_return_per_head=heads or {"act": train})
        return r

    full = rec("lf", [10.0, 11.0, 12.0, 13.0, 14.0], {"cell0": [1.0] * 5, "cell1": [2.0] * 5, "cell2": [3.0] * 5})
    runs = {("seaquest", "lf"): full, ("seaquest", "lf-nofwd"): rec("lf-nofwd", [0.0, 1.0, 2.0, 3.0, 4.0])}
    md = "\n".join(report.claims_section(runs, ["seaquest"], ("lf", "ad")))
    assert (
        "| forward connections carry what the lower cells need (full vs forward connections off) | Seaquest | lf" in md
    )
    assert "| 10.0 [" in md and "| supported |" in md
    assert "| the upper cells use what the lower compute (cell2 vs cell0, final eval) | Seaquest | lf | 3.0 | 1.0" in md
    # what has not run yet is listed, not judged
    assert "Waiting for runs: depth helps, though no error crosses cells (seaquest, lf)" in md
    assert "(seaquest, ad)" in md
    # another experiment's full variants: their own ablations (<full>-nofwd), not lf's
    runs = {("seaquest", "lf-pqn"): full, ("seaquest", "lf-pqn-nofwd"): rec("lf-pqn-nofwd", [20.0] * 5)}
    md = "\n".join(report.claims_section(runs, ["seaquest"], ("lf-pqn",)))
    assert "| Seaquest | lf-pqn | 12.0 | 20.0 | -8.0 [" in md and "| not supported |" in md
    assert "(seaquest, ad)" not in md
    # runs at two budgets are not an ablation: listed, not judged
    for r, n in ((full, 10_000), (runs[("seaquest", "lf-pqn-nofwd")], 5_000)):
        r.summary["total_steps"] = n
    md = "\n".join(report.claims_section(runs, ["seaquest"], ("lf-pqn",)))
    assert "| forward connections carry what the lower cells need (full vs forward connections off) |" not in md
    assert "Not compared (the runs' budgets differ): forward connections carry what the lower cells need" in md
    assert "10,000 against lf-pqn-nofwd's 5,000 steps" in md
    assert "| supported | 10,000 |" in md  # the upper cells: one run, judged, at its steps
    # a full run still going (no summary yet) waits, as its ablations do
    partial = report.RunRecord("lf-pqn", "cpu", "seaquest", "lf-pqn", dict(num_seeds=5))
    md = "\n".join(report.claims_section({("seaquest", "lf-pqn"): partial}, ["seaquest"], ("lf-pqn",)))
    assert "Waiting for runs: forward connections carry what the lower cells need (seaquest, lf-pqn)" in md


def test_the_heads_table_gives_every_heads_final_eval_of_the_runs_with_more_than_one():
    def rec(name, heads):
        r = report.RunRecord(name, "cpu", "seaquest", name, {})
        r.summary = dict(eval_return_per_head=heads)
        return r

    runs = {
        ("seaquest", "lf"): rec("seaquest-lf", {"act": [4.0, 6.0], "cell0": [1.0, 3.0], "cell1": [2.0, 2.0]}),
        ("seaquest", "dqn"): rec("seaquest-dqn", {"act": [9.0, 9.0]}),  # one head: nothing to set apart
        ("seaquest", "ad"): None,
    }
    md = "\n".join(report.heads_table(runs))
    assert "| run | act | cell0 | cell1 |" in md
    assert "| seaquest-lf | 5.0 ± 1.0 | 2.0 ± 1.0 | 2.0 ± 0.0 |" in md  # mean ± SE over the seeds, by hand
    assert "seaquest-dqn" not in md
    assert report.heads_table({("seaquest", "dqn"): runs[("seaquest", "dqn")]}) == []


def test_the_context_section_judges_burn_in_against_stored_and_says_how_old_the_stored_contexts_are():
    from experiments.definitions import RunSpec, run_overrides
    from lfjax.config import make_config

    def rec(variant, train, wall):
        cfg = make_config(run_overrides(RunSpec("asterix", variant, "cpu"))).to_dict()
        r = report.RunRecord(variant, "cpu", "asterix", variant, cfg, wall_seconds=wall)
        r.summary = dict(train_return=train)
        return r

    runs = {
        ("asterix", "ad"): rec("ad", [1.0, 2.0, 3.0, 4.0, 5.0], 600.0),
        ("asterix", "ad-burnin"): rec("ad-burnin", [11.0, 12.0, 13.0, 14.0, 15.0], 1800.0),
    }
    md = "\n".join(report.context_section(runs, ["asterix", "breakout"]))
    # the cpu preset's replay: 200k transitions over 16 envs, uniform ends: (12,500 - 1) / 2 vectorised
    # steps x 16 envs = 99,992 env steps; ad updates once per 8 env steps: 12,499 updates
    assert (
        "| Asterix | 3.0 | 13.0 | 10.0 [" in md
        and "| supported | 10 min / 30 min | 99,992 env steps, 12,499 updates |" in md
    )
    assert "cannot say whether staleness predicts the gap" in md
    assert "Waiting for runs: breakout (ad, ad-burnin)." in md


def test_the_command_shards_each_runs_seeds_over_split_cpu_devices(tmp_path):
    """``python -m experiments.run`` in a process of its own splits the CPU before
    anything starts the backend (cpu_devices=auto: the tiny budget's 2 seeds)."""
    args = [sys.executable, "-m", "experiments.run", "classic", "budget=tiny", f"root={tmp_path}"]
    args += ["games=cartpole", "agents=dqn", "progress=false"]
    res = subprocess.run(args, env=cli_env(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    cfg = json.loads((tmp_path / "runs" / "tiny" / "cartpole-dqn" / "config.json").read_text())
    assert (cfg["num_seeds"], cfg["devices"]) == (2, 2)


def test_single_cell_runs_are_counted_before_the_backend_starts():
    """The single-cell ablations' width needs the env's shapes (gymnax, which starts the
    backend on import): counting the runs must not import it, or the CPU stays one
    device for every run of the command (the 5-seed ablations-pqn ran so until 2026-12-23)."""
    code = (
        "from experiments.definitions import runs_of\n"
        "from experiments.run import split_cpu_for\n"
        "specs = runs_of('ablations-pqn', 'cpu', ('seaquest',), ('lf-pqn', 'lf-pqn-single'))\n"
        "print(split_cpu_for('auto', specs))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], env=cli_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split()[-1] == "5"  # 5 seeds: 5 devices
    # and the single cell's overrides still get their matched width once counted
    spec = next(s for s in runs_of("ablations-pqn", "cpu", ("seaquest",)) if s.variant == "lf-pqn-single")
    assert len(run_overrides(spec)["layers"]) == 1 and "layers" not in run_overrides(spec, single_width=False)


def test_the_numpy_minatar_runs_differ_from_gymnaxs_only_in_the_env():
    from experiments.definitions import BUDGETS, base_game, game_env

    assert base_game("breakout_numpy") == "breakout" and game_env("breakout") == "breakout"
    assert game_env("breakout_numpy") == "gymnasium:MinAtar/Breakout-v1"
    specs = {s.game: s for s in runs_of("numpy-minatar", "cpu")}
    assert set(specs) == {"breakout", "breakout_numpy"}
    # gymnax's run is the minatar experiment's (one run directory, trained once)
    assert specs["breakout"].name == "breakout-lf" and specs["breakout_numpy"].name == "breakout_numpy-lf"
    jx, nx = (run_overrides(specs[g]) for g in ("breakout", "breakout_numpy"))
    assert nx.pop("env") == "gymnasium:MinAtar/Breakout-v1" and jx.pop("env") == "breakout"
    assert nx == jx
    assert BUDGETS["cpu"].steps_for("breakout_numpy") == BUDGETS["cpu"].steps_for("breakout") == 1_000_000
    # the original's run is set beside the paper's Breakout
    assert make_config(run_overrides(specs["breakout_numpy"])).num_envs == make_config(jx).num_envs


def _numpy_rec(game, train, final):
    r = report.RunRecord(f"{game}-lf", "cpu", game, "lf", dict(num_seeds=len(train), total_steps=1000))
    r.summary = dict(train_return=train, final_return=final)
    return r


def test_the_numpy_section_judges_the_two_games_alike_or_not_and_gives_one_sittings_speed():
    runs = {
        ("breakout", "lf"): _numpy_rec("breakout", [20.0, 21.0, 22.0], [13.0, 14.0, 15.0]),
        ("breakout_numpy", "lf"): _numpy_rec("breakout_numpy", [19.0, 21.0, 24.0], [12.0, 14.0, 16.0]),
    }
    speed = dict(
        file="2026-12-17-vm-host-env.json",
        meta=dict(date="2026-12-17T12:00:00"),
        rows=[
            dict(
                env="breakout", train_env_steps_per_s=1000.0, acting_env_steps_per_s=5e4, env_alone_env_steps_per_s=1e6
            ),
            dict(
                env="gymnasium:MinAtar/Breakout-v1",
                train_env_steps_per_s=800.0,
                acting_env_steps_per_s=5e3,
                env_alone_env_steps_per_s=2e4,
            ),
        ],
        ratios=dict(train=0.8, acting=0.1, env_alone=0.02),
    )
    md = "\n".join(report.numpy_section(runs, ["breakout", "breakout_numpy"], speed=speed))
    assert "| Breakout | 21.0 ± 0.6 / 14.0 ± 0.6 | 21.3 ± 1.5 / 14.0 ± 1.2 | 0.3 [" in md and "| yes |" in md
    assert "| `gymnasium:MinAtar/Breakout-v1` | 800 | 5,000 | 20,000 |" in md
    assert "numpy over gymnax, training: 0.80x" in md and "2026-12-17-vm-host-env.json" in md
    # a gap the seeds separate is said, with its sign
    runs[("breakout_numpy", "lf")] = _numpy_rec("breakout_numpy", [5.0, 6.0, 7.0], [1.0, 2.0, 3.0])
    md = "\n".join(report.numpy_section(runs, ["breakout", "breakout_numpy"]))
    assert "| -15.0 [" in md and "| gymnax higher |" in md
    assert "Speed: not measured yet" in md
    del runs[("breakout_numpy", "lf")]
    md = "\n".join(report.numpy_section(runs, ["breakout", "breakout_numpy"]))
    assert "Waiting for runs: breakout-lf and breakout_numpy-lf." in md
    assert (report._fmt(-0.04), report._fmt(-0.06), report._fmt(float("nan"))) == ("0.0", "-0.1", "-")


def test_the_report_reads_the_newest_host_env_sitting_and_passes_over_quick_ones(tmp_path):
    assert report.latest_host_env(tmp_path) is None
    for name, date in (("2026-12-16-vm-host-env.json", "a"), ("2026-12-17-vm-host-env.json", "b")):
        (tmp_path / name).write_text(json.dumps(dict(meta=dict(date=date))))
    (tmp_path / "2026-12-18-vm-quick-host-env.json").write_text(json.dumps(dict(meta=dict(date="quick"))))
    got = report.latest_host_env(tmp_path)
    assert got["meta"]["date"] == "b" and got["file"] == "2026-12-17-vm-host-env.json"


def test_every_diagnostic_sweep_run_is_a_valid_config():
    from experiments import sweeps
    from lfjax.config import make_config

    for sweep in sweeps.SWEEPS.values():
        assert sweep.runs, sweep.name
        for run in sweep.runs:
            cfg = make_config(sweeps.overrides(sweep, run))
            assert cfg.progress is False, (sweep.name, run)
