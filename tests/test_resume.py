"""Checkpoints and exact resume, SIGKILL/SIGINT fault injection, divergence guard."""

import csv
import os
import signal
import subprocess
import sys
import time

import pytest

from tests.test_cli import run_cli

RUN = [
    "env=cartpole",
    "total_steps=24000",
    "learning_starts=1000",
    "num_envs=4",
    "layers=[16,8]",
    "batch_size=16",
    "buffer_size=4000",
    "eval_episodes=2",
    "eval_max_steps=100",
    "log_interval=1000",
    "num_seeds=2",
    "progress=false",
]


def start(out, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "lfjax.train", *RUN, f"out={out}", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def rows(out):
    return list(csv.reader(open(out / "metrics.csv")))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    res = run_cli(*RUN, f"out={out}", "checkpoint_every=4000")
    assert res.returncode == 0, res.stderr
    return out


def wait_for(pred, proc, timeout=300):
    t0 = time.time()
    while not pred():
        assert proc.poll() is None, f"run ended before the fault could be injected: {proc.communicate()}"
        assert time.time() - t0 < timeout
        time.sleep(0.02)


def test_sigkill_then_resume_is_exact(reference, tmp_path):
    out = tmp_path / "run"
    proc = start(out, "checkpoint_every=4000")
    wait_for(lambda: (out / "checkpoint" / "state.msgpack").exists(), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    res = run_cli(f"resume={out}", "progress=false")
    assert res.returncode == 0, res.stderr
    assert "resuming" in res.stdout
    # every step exactly once, and the same numbers as the uninterrupted run
    got, want = rows(out), rows(reference)
    assert [r[:2] for r in got] == [r[:2] for r in want]
    assert got == want
    assert (out / "summary.json").read_text().count("final_return") >= 1
    a = (out / "checkpoint" / "params.msgpack").read_bytes()
    b = (reference / "checkpoint" / "params.msgpack").read_bytes()
    assert a == b


def test_sigint_writes_a_checkpoint_and_resumes(reference, tmp_path):
    out = tmp_path / "run"
    proc = start(out)  # no periodic checkpoints: only Ctrl-C writes one
    wait_for(lambda: (out / "metrics.csv").exists() and len(rows(out)) > 3, proc)  # early: most of the run is ahead
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert (out / "checkpoint" / "state.msgpack").exists()
    res = run_cli(f"resume={out}", "progress=false")
    assert res.returncode == 0, res.stderr
    assert rows(out) == rows(reference)


def test_an_interrupt_inside_a_chunk_call_is_held_until_it_returns():
    """The chunk call donates its state: Ctrl-C inside it lands after it, when the
    new state exists to be checkpointed (the test above, made independent of timing)."""
    from lfjax.drivers.driver import interrupts_held

    # a process started in the background (nohup cmd &) inherits SIGINT ignored, and
    # interrupts_held rightly raises nothing then: give this one Python's own handler
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
        reached = []
        with pytest.raises(KeyboardInterrupt):
            with interrupts_held():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)  # long enough for the handler to have run
                reached.append("end of the block")
        assert reached == ["end of the block"]
        assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers  # restored
    finally:
        signal.signal(signal.SIGINT, inherited)


def test_divergence_stops_with_seed_and_step(tmp_path):
    out = tmp_path / "run"
    res = run_cli(*RUN, f"out={out}", "lr=1e30", "total_steps=4000")
    assert res.returncode == 3, res.stderr
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("error: diverged at env step") and "seed(s) [0, 1]" in line, line
    assert "Traceback" not in res.stderr
    assert (out / "metrics.csv").exists()


def test_bad_resume_inputs(reference, tmp_path):
    res = run_cli(f"resume={tmp_path / 'nothing'}")
    assert res.returncode == 2 and "no config.json" in res.stderr
    res = run_cli(f"resume={reference}", "lr=0.1")
    assert res.returncode == 2 and "drop lr" in res.stderr
    # a truncated checkpoint is refused with a clear line
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text((reference / "config.json").read_text())
    (bad / "checkpoint").mkdir()
    data = (reference / "checkpoint" / "state.msgpack").read_bytes()
    (bad / "checkpoint" / "state.msgpack").write_bytes(data[: len(data) // 3])
    res = run_cli(f"resume={bad}", "progress=false")
    assert res.returncode == 2, res.stderr
    assert "unreadable" in res.stderr and "Traceback" not in res.stderr


def test_checkpoint_without_hyper_resumes_exactly(reference, tmp_path):
    """A checkpoint written before sweeps existed (no ``hyper`` in the state) resumes
    with the config's values and gives the same run."""
    import shutil

    from flax import serialization

    out = tmp_path / "old"
    proc = start(out, "checkpoint_every=4000")
    wait_for(lambda: (out / "checkpoint" / "state.msgpack").exists() and len(rows(out)) > 12, proc)
    proc.kill()
    proc.wait()
    path = out / "checkpoint" / "state.msgpack"
    raw = serialization.msgpack_restore(path.read_bytes())
    del raw["state"]["hyper"]
    path.write_bytes(serialization.msgpack_serialize(raw))
    res = run_cli(f"resume={out}")
    assert res.returncode == 0, res.stderr
    assert rows(out) == rows(reference)
    shutil.rmtree(out)


@pytest.mark.parametrize("where", ["after_chunk", "mid_dispatch"])
def test_interrupt_around_a_donated_chunk_loses_nothing_past_a_checkpoint(reference, tmp_path, monkeypatch, where):
    """Chunks consume (donate) the state. Interrupted after a chunk returned but
    before its metrics were written: the handler writes them and checkpoints the
    new state. Interrupted inside the call, after the state was consumed: the
    last periodic checkpoint stays as it was. Either way resume gives the
    uninterrupted run."""
    from lfjax import run as lfrun
    from lfjax.config import make_config, parse_overrides
    from lfjax.drivers import driver

    real = driver.sharded_fns
    calls = {"n": 0}

    def fns_that_stop(trainer, layout, donate=True):
        fns = real(trainer, layout, donate)

        def train_chunk(state, c):
            out = fns.train_chunk(state, c)  # the state is consumed here
            calls["n"] += 1
            if calls["n"] == 9:
                if where == "mid_dispatch":
                    raise KeyboardInterrupt  # the result never reaches the driver
                lfrun.MetricsWriter.write = write_once_interrupted
            return out

        def write_once_interrupted(self, *a):
            lfrun.MetricsWriter.write = real_write  # Ctrl-C once, here; the handler writes normally
            raise KeyboardInterrupt

        return fns._replace(train_chunk=train_chunk)

    real_write = lfrun.MetricsWriter.write
    monkeypatch.setattr(driver, "sharded_fns", fns_that_stop)
    monkeypatch.setattr(lfrun.MetricsWriter, "write", real_write)
    out = tmp_path / "run"
    cfg = make_config(parse_overrides([*RUN, f"out={out}", "checkpoint_every=4000"]))
    with pytest.raises(KeyboardInterrupt):
        lfrun.run(cfg, out)
    monkeypatch.setattr(lfrun.MetricsWriter, "write", real_write)
    monkeypatch.setattr(driver, "sharded_fns", real)
    from flax import serialization

    # 1 warm-up chunk, then the 9th train chunk: done (after_chunk) or lost (mid_dispatch)
    ck = serialization.msgpack_restore((out / "checkpoint" / "state.msgpack").read_bytes())
    assert int(ck["chunk"]) == (10 if where == "after_chunk" else 8)  # 8: the periodic one, untouched
    assert len(rows(out)) - 1 == 2 * (10 if where == "after_chunk" else 9)  # 2 seeds; resume trims to the checkpoint
    res = run_cli(f"resume={out}", "progress=false")
    assert res.returncode == 0, res.stderr
    assert rows(out) == rows(reference)


ONE_SEED = [a for a in RUN if not a.startswith("num_seeds=")] + ["num_seeds=1"]  # data_shards=auto: 2 on 2+ cores


@pytest.mark.parametrize("run", [ONE_SEED, RUN], ids=["one seed (data shards)", "two seeds"])
def test_a_time_limit_ends_the_sitting_cleanly_wherever_it_lands(tmp_path, run):
    """time_limit=1s lands in the setup, the first state's compile or a chunk: the command
    says why and where things stand, exits 130 and never crashes (an interrupt raised
    inside jax once left a data-sharded process to segfault at exit)."""
    out = tmp_path / "run"
    res = run_cli(*run, f"out={out}", "checkpoint_every=4000", "time_limit=1s")
    assert res.returncode == 130, (res.returncode, res.stderr)
    assert f"lfjax: time_limit=1s reached; continue with resume={out}" in res.stderr
    if run is ONE_SEED and (os.cpu_count() or 1) > 1:  # the bound changes nothing of the run: still 2 shards
        assert "data_shards=2" in res.stdout, res.stdout
    assert "Traceback" not in res.stderr and "Fatal" not in res.stderr
    if "interrupted before the first chunk" in res.stderr:
        assert not (out / "config.json").exists()  # nothing to resume: the same command starts afresh
        assert run_cli(*run, f"out={out}", "total_steps=2000").returncode == 0
    else:
        assert "checkpoint, metrics and parameters are in" in res.stderr
        assert run_cli(f"resume={out}", "progress=false").returncode == 0


def _sigterm_in(monkeypatch, name: str, call):
    """``call()`` with a SIGTERM sent as ``driver.<name>`` starts (as kill -TERM would, while
    it compiles); what it returns, the signal handlers restored after it."""
    from lfjax.drivers import driver

    real = getattr(driver, name)

    def interrupted(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return real(*args, **kwargs)

    monkeypatch.setattr(driver, name, interrupted)
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        return call()
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])


def test_an_interrupt_while_the_first_state_compiles_lands_after_it(tmp_path, monkeypatch, capsys):
    from lfjax import run as lfrun
    from lfjax.config import make_config, parse_overrides

    def run():
        lfrun.graceful_stop_signals()
        lfrun.run(make_config(parse_overrides(RUN)), out)

    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt) as stopped:
        _sigterm_in(monkeypatch, "initial", run)
    assert not isinstance(stopped.value, lfrun.StoppedFinished)  # a driver of several runs redoes this one
    err = capsys.readouterr().err
    assert f"lfjax: interrupted before the first chunk; nothing trained, {out} left as it was" in err
    assert list(out.iterdir()) == []


def test_an_interrupt_in_the_final_evaluation_lands_after_the_summary(tmp_path, monkeypatch, capsys):
    """The run is finished: the command exits 0 and says nothing of resuming it."""
    import json

    from lfjax import run as lfrun
    from lfjax.config import make_config, parse_overrides

    out = tmp_path / "run"
    assert _sigterm_in(monkeypatch, "evaluate", lambda: lfrun.run_cli([*RUN, f"out={out}"])) == 0
    err = capsys.readouterr().err
    assert "lfjax: interrupted after the final evaluation; the run is finished" in err
    assert "resume=" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["final_return"]) == make_config(parse_overrides(RUN)).num_seeds


def test_a_resumed_state_runs_the_programs_it_was_saved_from():
    """A state back from the host (a checkpoint, as a resume loads it) is typed and placed
    as the chunk programs were compiled for: the resumed chunk compiles nothing. (Before,
    gymnax's weakly typed scalars came back strong, and every resume compiled each chunk
    program again, which the persistent cache missed too.)"""
    import jax

    from lfjax.config import make_config
    from lfjax.drivers import driver

    cfg = make_config(
        env="breakout", total_steps=3000, layers=(8, 6, 6), num_envs=4, batch_size=16, buffer_size=2000,
        learning_starts=500, progress=False, data_shards=1,
    )  # fmt: skip
    s = driver.setup(cfg)
    c = driver.warm_up(s, driver.initial(s))
    c, m = driver.step(s, c)
    jax.block_until_ready(m)
    compiles, listening = [], [True]
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: (
            compiles.append(event) if listening[0] and event == "/jax/core/compile/backend_compile_duration" else None
        )
    )
    try:
        c = driver.Carry(driver.from_host(s.layout, driver.to_host(s.layout, c.state)), c.chunk)
        c, m = driver.step(s, c)
        jax.block_until_ready(m)
    finally:
        listening[0] = False
    assert compiles == []
