"""TensorBoard output (``tensorboard=true``, lfjax.io.tb): the event files hold the metrics rows.

Read back with TensorBoard's own reader (tensorboardX, the writer, has none);
both come with the extra ``pip install -e ".[tensorboard]"``. The CLI end to end
is checked on the CLI's smoke run (tests/test_cli.py).
"""

import csv
import sys

import numpy as np
import pytest

from lfjax.config import ConfigError
from lfjax.io.store import MetricsWriter
from lfjax.io.tb import INSTALL_HINT, TensorBoardWriter, run_dir_name, summary_writer_class, tag
from lfjax.learners.trainer import ChunkMetrics


def read_scalars(run_dir):
    """``{tag: {step: value}}`` of one run's event files, by TensorBoard's EventAccumulator."""
    pytest.importorskip("tensorboard", reason="the tensorboard extra is not installed: pip install -e '.[tensorboard]'")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {t: {e.step: e.value for e in acc.Scalars(t)} for t in acc.Tags()["scalars"]}


def assert_events_hold_rows(out, num_runs: int, label_cols=("seed",)):
    """Every value of every ``metrics.csv`` row of ``out`` is in ``out/tb/<run>/`` at the row's env step."""
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and len(rows) % num_runs == 0
    by_run: dict[str, list[dict]] = {}
    for r in rows:
        label = {k: int(r[k]) for k in ("point", "seed") if k in r}
        by_run.setdefault(run_dir_name(label), []).append(r)
    assert len(by_run) == num_runs
    for name, run_rows in by_run.items():
        got = read_scalars(out / "tb" / name)
        steps = [int(r["env_steps"]) for r in run_rows]
        assert sorted(got["perf/steps_per_second"]) == steps
        assert all(v > 0 for v in got["perf/steps_per_second"].values())
        for r in run_rows:
            s = int(r["env_steps"])
            for col, raw in r.items():
                if col in label_cols or col == "env_steps":
                    continue
                # event files hold float32 (simple_value)
                np.testing.assert_equal(got[tag(col)][s], np.float32(float(raw)), err_msg=f"{name} {col} at {s}")
        assert set(got) == {tag(c) for c in run_rows[0] if c not in label_cols and c != "env_steps"} | {
            "perf/steps_per_second"
        }


def chunk(step, runs=2, cells=2, offset=0.0):
    """A ChunkMetrics of ``runs`` rows with distinct, known values (a nan return in run 1)."""
    base = np.arange(runs, dtype=np.float32)[:, None] + offset
    ret = np.array([step / 100 + offset + 0.5] + [np.nan] * (runs - 1), np.float32)
    return ChunkMetrics(
        env_steps=np.full(runs, step, np.int32),
        episodes=np.arange(runs, dtype=np.int32) + step // 100,
        return_mean=ret,
        length_mean=ret * 3,
        epsilon=np.full(runs, 1.0 - step / 1000, np.float32),
        loss=base + np.arange(cells, dtype=np.float32) * 0.25 + 0.125,
        q_mean=base - np.arange(cells, dtype=np.float32) * 0.5,
        h_norm=base * 10 + np.arange(cells, dtype=np.float32),
    )


@pytest.fixture
def tensorboardx():
    return pytest.importorskip(
        "tensorboardX", reason="the tensorboard extra is not installed: pip install -e '.[tensorboard]'"
    )


def test_every_csv_row_is_in_the_event_files(tmp_path, tensorboardx):
    labels = [{"seed": 0}, {"seed": 1}]
    tb = TensorBoardWriter(tmp_path / "tb", labels, ["seed"])
    w = MetricsWriter(tmp_path / "metrics.csv", 2, ["seed"], tensorboard=tb)
    for step in (100, 200, 300):
        w.write(chunk(step), labels)
    w.close()
    assert sorted(p.name for p in (tmp_path / "tb").iterdir()) == ["seed0", "seed1"]
    assert_events_hold_rows(tmp_path, 2)
    # and the reader is not vacuous: a known value, a nan kept as nan
    got = read_scalars(tmp_path / "tb" / "seed0")
    assert got["loss/cell1"][200] == 0.375 and got["train/return_mean"][300] == 3.5
    assert np.isnan(read_scalars(tmp_path / "tb" / "seed1")["train/return_mean"][100])


def test_sweep_runs_get_a_directory_each(tmp_path, tensorboardx):
    labels = [{"point": p, "lr": lr, "seed": s} for p, lr in enumerate((1e-4, 3e-4)) for s in (0, 1)]
    cols = ["point", "lr", "seed"]
    w = MetricsWriter(tmp_path / "metrics.csv", 1, cols, tensorboard=TensorBoardWriter(tmp_path / "tb", labels, cols))
    w.write(chunk(100, runs=4, cells=1), labels)
    w.close()
    names = sorted(p.name for p in (tmp_path / "tb").iterdir())
    assert names == ["point0-seed0", "point0-seed1", "point1-seed0", "point1-seed1"]
    assert_events_hold_rows(tmp_path, 4, label_cols=cols)


def test_resume_purges_the_events_past_the_checkpoint(tmp_path, tensorboardx):
    """As metrics.csv keeps only the checkpoint's rows, TensorBoard hides the later events."""
    labels = [{"seed": 0}]
    w = MetricsWriter(
        tmp_path / "metrics.csv", 2, ["seed"], tensorboard=TensorBoardWriter(tmp_path / "tb", labels, ["seed"])
    )
    for step in (100, 200, 300):
        w.write(chunk(step, runs=1), labels)
    w.close()
    # resumed from the checkpoint at step 100: rows 200 and 300 are written again, differently
    tb = TensorBoardWriter(tmp_path / "tb", labels, ["seed"], resume_step=100)
    w = MetricsWriter(tmp_path / "metrics.csv", 2, ["seed"], keep_rows=1, tensorboard=tb)
    w.write(chunk(200, runs=1, offset=7.0), labels)
    w.close()
    got = read_scalars(tmp_path / "tb" / "seed0")
    assert sorted(got["loss/cell0"]) == [100, 200]
    assert got["loss/cell0"][100] == 0.125 and got["loss/cell0"][200] == 7.125
    assert_events_hold_rows(tmp_path, 1)


def test_missing_tensorboardx_is_one_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import fails, as when not installed
    with pytest.raises(ConfigError, match="needs tensorboardX"):
        summary_writer_class()
    from lfjax.run import run_cli

    assert run_cli(["env=cartpole", "tensorboard=true", f"out={tmp_path / 'o'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {INSTALL_HINT}"]
    assert not (tmp_path / "o").exists()


def test_tags():
    assert tag("loss_cell2") == "loss/cell2" and tag("q_mean_cell0") == "q_mean/cell0"
    assert tag("h_norm_cell1") == "h_norm/cell1" and tag("return_mean") == "train/return_mean"
    assert (
        run_dir_name({"seed": 3}) == "seed3" and run_dir_name({"point": 1, "gamma": 0.9, "seed": 0}) == "point1-seed0"
    )
