"""The evaluation along a run (``eval_every``): evals.csv, and training left as it was."""

import csv
import json

import pytest

from lfjax import run as lfrun
from lfjax.config import ConfigError, make_config
from lfjax.io.store import read_clock, read_evals
from tests.helpers import tiny_cfg

# 2 seeds, 3000 steps in 30 chunks of 100 (4 envs); an evaluation every 10 chunks
TINY = dict(num_seeds=2, total_steps=3000, log_interval=100, eval_episodes=3)


def _train(out, **kw):
    cfg = tiny_cfg(**TINY, out=str(out), **kw)
    return lfrun.run(cfg, lfrun.prepare_out_dir(cfg)), cfg


@pytest.fixture(scope="module")
def plain_and_evaluated(tmp_path_factory):
    root = tmp_path_factory.mktemp("evals")
    plain, _ = _train(root / "plain")
    evaluated, cfg = _train(root / "evaluated", eval_every=1000)
    return root, plain, evaluated, cfg


def test_evaluating_along_the_run_changes_no_training_number(plain_and_evaluated):
    root, plain, evaluated, _ = plain_and_evaluated
    for name in ("metrics.csv", "checkpoint/params.msgpack"):
        assert (root / "plain" / name).read_bytes() == (root / "evaluated" / name).read_bytes(), name
    for key in ("train_return", "final_return", "greedy_return", "eval_return_per_head"):
        assert plain[key] == evaluated[key], key
    assert not (root / "plain" / "evals.csv").exists()
    assert evaluated["eval_along_seconds"] > 0 and plain["eval_along_seconds"] == 0


def test_evals_csv_has_every_head_at_every_point_and_ends_at_the_final_evaluation(plain_and_evaluated):
    root, _, evaluated, cfg = plain_and_evaluated
    rows = read_evals(root / "evaluated" / "evals.csv")
    heads = [*evaluated["eval_return_per_head"], "greedy"]
    assert heads[:2] == ["act", "cell0"]
    assert sorted({r["env_steps"] for r in rows}) == [1000, 2000, 3000]
    assert len(rows) == 3 * 2 * len(heads)  # points x seeds x heads
    assert all(r["episodes"] == cfg.eval_episodes for r in rows)
    last = {(r["seed"], r["head"]): r["return_mean"] for r in rows if r["env_steps"] == 3000}
    for head, per_seed in evaluated["eval_return_per_head"].items():
        assert [last[(s, head)] for s in (0, 1)] == pytest.approx(per_seed, rel=1e-6)
    assert [last[(s, "greedy")] for s in (0, 1)] == pytest.approx(evaluated["greedy_return"], rel=1e-6)
    # each point has its own episodes: the first and last evaluations differ somewhere
    first = {(r["seed"], r["head"]): r["return_mean"] for r in rows if r["env_steps"] == 1000}
    assert first != last


def test_an_interrupted_run_resumes_to_the_same_evals(plain_and_evaluated, tmp_path, monkeypatch):
    """Interrupted just after the evaluation at 2000 steps was written, then resumed:
    evals.csv ends as the uninterrupted run's, with no point lost or written twice."""
    root, *_ = plain_and_evaluated
    out = tmp_path / "run"
    real_write = lfrun.EvalWriter.write

    def write_then_interrupt(self, env_steps, ev, labels):
        real_write(self, env_steps, ev, labels)
        if env_steps == 2000:
            raise KeyboardInterrupt

    monkeypatch.setattr(lfrun.EvalWriter, "write", write_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        _train(out, eval_every=1000)
    monkeypatch.undo()
    cfg = make_config(json.loads((out / "config.json").read_text()))
    lfrun.run(cfg, out, resume=True)
    for name in ("evals.csv", "metrics.csv"):
        with open(out / name) as a, open(root / "evaluated" / name) as b:
            assert list(csv.reader(a)) == list(csv.reader(b)), name


def test_clock_csv_times_every_chunk_and_counts_the_evaluations_apart(plain_and_evaluated):
    root, plain, evaluated, cfg = plain_and_evaluated
    for name, summary in (("plain", plain), ("evaluated", evaluated)):
        rows = read_clock(root / name / "clock.csv")
        assert [r["env_steps"] for r in rows] == list(range(100, 3001, 100)), name  # every chunk, per run
        assert {r["sitting"] for r in rows} == {1}
        seconds = [r["seconds"] for r in rows]
        assert seconds == sorted(seconds) and seconds[0] > 0
        # the last chunk ends before the final evaluation: within the sitting's training clock
        assert seconds[-1] == pytest.approx(summary["train_seconds"] + summary["eval_along_seconds"], abs=0.5)
    along = [r["eval_seconds"] for r in read_clock(root / "evaluated" / "clock.csv")]
    assert along[8] == 0 and along[9] > 0  # the first evaluation runs after chunk 10 (1000 steps)
    assert along[-1] == pytest.approx(evaluated["eval_along_seconds"], abs=1e-3)
    assert all(r["eval_seconds"] == 0 for r in read_clock(root / "plain" / "clock.csv"))


def test_a_resumed_sitting_appends_its_own_clock_rows(tmp_path, monkeypatch):
    """Stopped after chunk 12 (its checkpoint at 10, so 11 and 12 are redone), resumed:
    the first sitting's rows stay, the second's start again after the checkpoint."""
    out = tmp_path / "run"
    cfg = tiny_cfg(**TINY, out=str(out), checkpoint_every=1000)
    real_write = lfrun.ClockWriter.write

    def write_then_kill(self, env_steps, eval_seconds=0.0):
        real_write(self, env_steps, eval_seconds)
        if env_steps == 1200:
            raise SystemExit("killed")  # not an interrupt: no checkpoint at 1200, as after a SIGKILL

    monkeypatch.setattr(lfrun.ClockWriter, "write", write_then_kill)
    with pytest.raises(SystemExit):
        lfrun.run(cfg, lfrun.prepare_out_dir(cfg))
    monkeypatch.undo()
    lfrun.run(make_config(json.loads((out / "config.json").read_text())), out, resume=True)
    rows = read_clock(out / "clock.csv")
    first = [r["env_steps"] for r in rows if r["sitting"] == 1]
    second = [r["env_steps"] for r in rows if r["sitting"] == 2]
    assert first == list(range(100, 1201, 100))
    assert second == list(range(1100, 3001, 100))


def test_a_negative_eval_every_is_a_one_line_error():
    with pytest.raises(ConfigError, match=r"eval_every=-5: must be >= 0"):
        tiny_cfg(eval_every=-5)
