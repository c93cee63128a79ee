"""The timing loops the benchmarks share: a compiled call's seconds, a run's train
and warm-up chunks as the CLI drives them, the env alone, an earlier commit's
training row from a worktree.

Every figure: compiled, after warm-up, ``jax.block_until_ready``; compile time
apart. The benchmark modules (``benchmarks.throughput`` and the ones it runs as
sections, ``seed_devices``, ``sweep_devices``, ``data_shards``, ...) import these
from here, so none of them imports another's entry point.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from lfjax import envs
from lfjax.drivers import driver
from lfjax.drivers.threefry import unroll_threefry_on_cpu
from lfjax.kernels.replay import Transition

# the benchmarks time what the command lines run (lfjax.drivers.threefry)
unroll_threefry_on_cpu()


def timeit(fn, *args, repeats=5, inner=1):
    """(compile seconds, min seconds per call, median seconds per call)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            out = fn(*args)
        jax.block_until_ready(out)
        times.append((time.perf_counter() - t0) / inner)
    return compile_s, float(np.min(times)), float(np.median(times))


def interleaved_medians(calls: dict, rounds: int) -> dict:
    """The median wall seconds of each of ``calls`` (name -> a function of no arguments
    that blocks until its result is ready), timed in ``rounds`` interleaved rounds, one
    call of each per round, so that a drift of the machine's speed moves all alike."""
    times = {k: [] for k in calls}
    for _ in range(rounds):
        for k, call in calls.items():
            t0 = time.perf_counter()
            call()
            times[k].append(time.perf_counter() - t0)
    return {k: sorted(v)[len(v) // 2] for k, v in times.items()}


def matmul_peak(n=1024, repeats=10):
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    _, best, med = timeit(f, a, repeats=repeats, inner=5)
    return dict(n=n, gflops_best=2 * n**3 / best / 1e9, gflops_median=2 * n**3 / med / 1e9)


def memory_bandwidth(mbytes=64, repeats=10):
    """GB/s of a jitted elementwise pass (read + write) over a float32 array: the
    roofline of an optimiser step, which reads and writes every parameter."""
    x = jnp.ones((mbytes * 2**20 // 4,), jnp.float32)
    f = jax.jit(lambda x: x * 0.5 + 1.0)
    _, best, med = timeit(f, x, repeats=repeats, inner=5)
    return dict(
        mbytes=mbytes, gbytes_per_s_best=2 * x.nbytes / best / 1e9, gbytes_per_s_median=2 * x.nbytes / med / 1e9
    )


def fake_batch(agent, spec, batch, seq_len):
    k = jax.random.split(jax.random.key(1), 7)
    b, s = batch, seq_len
    obs, next_obs = ((jax.random.uniform(k_o, (b, s, spec.obs_dim)) < 0.1).astype(spec.obs_dtype) for k_o in k[:2])
    return Transition(
        obs=obs,
        action=jax.random.randint(k[2], (b, s), 0, spec.num_actions),
        reward=jax.random.normal(k[3], (b, s)),
        terminated=jax.random.bernoulli(k[4], 0.05, (b, s)),
        # Not obs itself: with next_obs == obs, XLA shares the online net's
        # forward over s_t and s_t+1 in DQN's update (the same input, the same
        # weights), which no real batch allows; LF's differ by their context.
        next_obs=next_obs,
        is_first=jax.random.bernoulli(k[4], 0.05, (b, s)),
        context=None if agent.context_shape is None else jnp.abs(jax.random.normal(k[6], (b, s, *agent.context_shape))),
    )


def updates_in_scan(agent, batch, n):
    """``n`` updates in one jitted ``lax.scan``: the parameters and optimiser
    state are a loop carry, updated in place, as in the harness (a lone jitted
    update must copy its non-donated inputs, which favours other layouts)."""

    @jax.jit
    def many(params, opt_state):
        def body(c, _):
            p, o = c
            p, o, _ = agent.update(p, params, o, batch)
            return (p, o), None

        return jax.lax.scan(body, (params, opt_state), None, n)[0]

    return many


# A tiny LF run on Breakout (seed scaling, benchmarks.replay_size)
TINY_RUN = dict(
    agent="lf",
    env="breakout",
    progress=False,
    layers=(32, 16),
    total_steps=8000,
    learning_starts=2000,
    log_interval=2000,
    num_envs=4,
    batch_size=32,
    train_every=4,
)


def train_timer(cfg, donate=True):
    """A compiled, warmed-up run, driven as the CLI drives it (:mod:`lfjax.drivers.driver`):
    ``(row, time_chunk)``, where ``time_chunk()`` runs the next train chunk and
    returns its env steps per second (all runs)."""
    s = driver.setup(cfg, donate=donate)
    carry = driver.warm_up(s, driver.initial(s))
    t0 = time.perf_counter()
    carry, m = driver.step(s, carry)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    box = dict(carry=carry)

    def time_chunk() -> float:
        t0 = time.perf_counter()
        box["carry"], m = driver.step(s, box["carry"])
        jax.block_until_ready(m)
        return s.trainer.shape.chunk_steps * s.grid.num_runs / (time.perf_counter() - t0)

    row = dict(
        env=cfg.env,
        agent=cfg.agent,
        layer_update=cfg.layer_update if cfg.agent in ("lf", "ad") else "-",
        num_seeds=cfg.num_seeds,
        num_envs=cfg.num_envs,
        batch=cfg.batch_size,
        train_every=cfg.train_every,
        context=cfg.context,
        layers=list(cfg.layers),
        runs=s.grid.num_runs,
        chunk_steps=s.trainer.shape.chunk_steps,
        first_chunk_s_incl_compile=compile_s,
    )
    return row, time_chunk


def timed_chunks(cfg, chunks: int) -> dict:
    """``chunks`` train chunks after :func:`train_timer`'s warm-up and compile: the median
    chunk's env steps/s (all runs), the median and fastest chunk's seconds."""
    row, time_chunk = train_timer(cfg)
    steps = row["chunk_steps"] * row["runs"]
    times = sorted(steps / time_chunk() for _ in range(chunks))
    med = times[len(times) // 2]
    return dict(
        runs=row["runs"],
        env_steps_per_s=steps / med,
        chunk_s_median=med,
        chunk_s_min=times[0],
        first_chunk_s_incl_compile=row["first_chunk_s_incl_compile"],
    )


def bench_train(cfg, repeats=1, chunks=2, donate=True):
    """Env steps per second of the harness's train chunks (after warm-up and compile).

    ``donate=False``: the chunks keep their input state (a second replay per call),
    as lfjax's driver did before it donated; for the side-by-side row.
    """
    row, time_chunk = train_timer(cfg, donate)
    secs = sum(1 / time_chunk() for _ in range(chunks))
    return dict(row, env_steps_per_s=chunks / secs)


def bench_train_rounds(cfgs, rounds=3, between=None):
    """Rows timed in rounds (every row one chunk per round, so that a drift of the
    machine's speed moves all rows alike); each row's median. ``between(i)`` runs
    after round ``i`` (the baseline's subprocess, interleaved in time)."""
    timers = [train_timer(c) for c in cfgs]
    rates = [[] for _ in cfgs]
    for i in range(rounds):
        for r, (_, time_chunk) in zip(rates, timers, strict=True):
            r.append(time_chunk())
        if between is not None:
            between(i)
    return [
        dict(row, env_steps_per_s=float(np.median(r)), env_steps_per_s_rounds=r)
        for (row, _), r in zip(timers, rates, strict=True)
    ]


def bench_acting(cfg, chunks=2):
    """Env steps per second of the warm-up chunks (acting and replay writes, no updates)."""
    s = driver.setup(cfg)
    assert 1 + chunks <= s.trainer.shape.warmup_chunks, "every chunk timed must be a warm-up chunk"
    carry, m = driver.step(s, driver.initial(s))  # chunk 0: compiles
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(chunks):
        carry, m = driver.step(s, carry)
    jax.block_until_ready(m)
    return chunks * s.trainer.shape.chunk_steps * s.grid.num_runs / (time.perf_counter() - t0)


def bench_env_alone(name, num_envs=16, steps=2000):
    spec = envs.make_env(name)

    @jax.jit
    def run(key):
        obs, state = envs.reset(spec, key, num_envs)

        def body(c, k):
            state = c
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (num_envs,), 0, spec.num_actions)
            _, state, r, *_ = envs.step(spec, ks, state, a)
            return state, r.sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))[1].sum()

    _, best, med = timeit(run, jax.random.key(0), repeats=3)
    return dict(env=name, num_envs=num_envs, env_steps_per_s=steps * num_envs / med)


# Run in an earlier commit's worktree, where bench_train lives in benchmarks.throughput
# (today's throughput still has the name, imported from here)
BASELINE_SCRIPT = """
import json, sys
from benchmarks.throughput import bench_train
from lfjax.config import make_config
env, tiny = sys.argv[1], json.loads(sys.argv[2])
cfg = make_config(agent="lf", env=env, progress=False, **tiny)
if not tiny:
    cfg = make_config(dict(cfg.to_dict(), log_interval=8_000))
print(json.dumps(bench_train(cfg, chunks=3)))
"""


# --quick's whole-training size (a baseline commit's row gets the same overrides)
QUICK_TRAIN = dict(total_steps=4000, learning_starts=1000, log_interval=1000, layers=(16, 16))


def at_commit(commit: str, script: str, args: list[str]) -> tuple[str, dict]:
    """``python -c script args`` with an earlier commit's lfjax (a temporary git
    worktree, a subprocess): ``(its short sha, its last stdout line as JSON)``."""
    repo = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as tmp:
        wt = Path(tmp) / "baseline"
        subprocess.run(
            ["git", "-C", str(repo), "worktree", "add", "--detach", str(wt), commit], check=True, capture_output=True
        )
        try:
            sha = subprocess.run(
                ["git", "-C", str(wt), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
            ).stdout.strip()
            proc = subprocess.run(
                [sys.executable, "-c", script, *args],
                cwd=wt,
                env=dict(os.environ, PYTHONPATH=str(wt)),
                capture_output=True,
                text=True,
                check=False,
            )
        finally:
            subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(wt)], capture_output=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{commit}: the script failed: {proc.stderr.strip().splitlines()[-1:]}")
    return sha, json.loads(proc.stdout.strip().splitlines()[-1])


def baseline_train(commit: str, env: str, tiny: dict) -> dict:
    """LF's training row (its own cpu preset) at an earlier commit, from a temporary
    git worktree, in a subprocess: the same sitting as today's row beside it."""
    sha, row = at_commit(commit, BASELINE_SCRIPT, [env, json.dumps(tiny)])
    row.update(layer_update=f"fused @ {sha} (baseline)", baseline=sha)
    return row


def child_json(module: str, args: list[str], devices: int) -> dict:
    """``python -m module args`` on ``devices`` forced host devices: its last stdout line as JSON."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    env_vars = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-m", module, *args], env=env_vars, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{module} {' '.join(args)} (devices={devices}) failed: {res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


# One training row (``ENV:AGENT:LEARNER``: the cpu preset, one seed, one device) timed in a
# fresh process, so that its environment (XLA_FLAGS, LFJAX_THREEFRY) is its own.
ROW_CHILD = """
import json, sys
from benchmarks.timing import timed_chunks
from lfjax.config import make_config
env, agent, learner = sys.argv[1].split(":")
steps = 16384 if learner == "pqn" else 8000
cfg = make_config(env=env, preset="cpu", agent=agent, learner=learner, progress=False, data_shards=1,
                  log_interval=steps, learning_starts=steps, total_steps=steps * (int(sys.argv[2]) + 4))
r = timed_chunks(cfg, int(sys.argv[2]))
print(json.dumps(dict(env_steps_per_s=r["env_steps_per_s"], first_chunk_s=r["first_chunk_s_incl_compile"])))
"""


def parse_train_row(text: str, who: str) -> str:
    """``ENV:AGENT:LEARNER`` as given, or a one-line exit naming what is accepted."""
    parts = text.split(":")
    if len(parts) != 3 or parts[2] not in ("replay", "pqn"):
        raise SystemExit(f"{who}: row {text!r}; accepted: ENV:AGENT:LEARNER, LEARNER replay or pqn")
    return text


def child_train_row(row: str, chunks: int, env_vars: dict, who: str) -> dict:
    """:data:`ROW_CHILD` for ``row`` in a child process with ``env_vars`` added to the
    environment: ``{env_steps_per_s, first_chunk_s}`` (the median of ``chunks`` train chunks)."""
    out = subprocess.run(
        [sys.executable, "-c", ROW_CHILD, row, str(chunks)],
        capture_output=True,
        text=True,
        env=dict(os.environ, **env_vars),
        timeout=1800,
    )
    if out.returncode != 0:
        raise SystemExit(f"{who}: {row} ({env_vars}) failed: {out.stderr[-500:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])
