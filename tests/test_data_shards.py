"""Data parallelism inside one run (``data_shards``): the whole batch's update from the
shards' halves, one set of parameters, exact resume, the CLI, and what is refused.

The multi-device checks run in subprocesses: a process's CPU device count is fixed
when XLA starts, and this suite's processes have one (conftest)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from lfjax.config import ConfigError, make_config, parse_overrides
from lfjax.drivers.sharding import resolve_data_shards
from tests.helpers import cli_check, cli_env, cli_train

TINY = dict(
    env="breakout",
    preset="cpu",
    total_steps=3000,
    layers=(8, 6, 6),
    dqn_layers=(16, 16),
    num_envs=4,
    batch_size=16,
    buffer_size=2000,
    learning_starts=500,
    eval_episodes=2,
    eval_max_steps=100,
    progress=False,
)


# What the scripts below share (each runs in its own 2-device process).
SHARDS_PROLOGUE = """
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import Mesh, PartitionSpec as P

    def on_two_shards(step, args, sharded):
        # step(*args)[0] on a 2-device mesh, args split where sharded[i]; each shard's result stacked
        mesh = Mesh(np.asarray(jax.devices()[:2]), ("data",))
        def on_shard(*a):
            return jax.tree.map(lambda v: v[None], step(*a)[0])
        specs = tuple(P("data") if s else P() for s in sharded)
        f = jax.shard_map(on_shard, mesh=mesh, in_specs=specs, out_specs=P("data"), check_vma=False)
        return jax.jit(f)(*args)

    def compare(got, whole):
        # the worst gap of either shard from the whole batch's result, and whether the shards agree
        g, w = jax.tree.leaves(got), jax.tree.leaves(whole)
        err = max(float(jnp.max(jnp.abs(x[i] - y))) for x, y in zip(g, w) for i in range(2))
        return f"{err:.3g}", all(bool(jnp.all(x[0] == x[1])) for x in g)

    def replicas_equal(tree):
        # every leaf the same on both devices, bit for bit: one set of parameters
        return all(np.array_equal(*[np.asarray(x.data) for x in leaf.addressable_shards])
                   for leaf in jax.tree.leaves(tree))

    COMPILES, COMPILE_EVENT = [], "/jax/core/compile/backend_compile_duration"
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: COMPILES.append(event) if event == COMPILE_EVENT else None
    )

    def resumes_exactly(driver, s, host):
        # halfway through, to the host and back, to the end: the straight run's numbers,
        # and with the programs it ran (a resumed state placed or typed otherwise is a compile)
        c = driver.initial(s)
        for _ in range(s.trainer.shape.num_chunks // 2):
            c, _ = driver.step(s, c)
        before = len(COMPILES)
        c = driver.Carry(driver.from_host(s.layout, driver.to_host(s.layout, c.state)), c.chunk)
        c = driver.drive(s, c)
        pairs = zip(jax.tree.leaves(driver.to_host(s.layout, c.state)), jax.tree.leaves(host))
        return all(np.array_equal(x, y) for x, y in pairs) and len(COMPILES) == before
"""


def run_script(code: str, devices: int = 2, timeout: int = 600) -> list[str]:
    env = cli_env(devices=devices)
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True, timeout=timeout
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()


def run_with_helpers(code: str) -> list[str]:
    return run_script(SHARDS_PROLOGUE + code)


UPDATE_ON_SHARDS = """
    from lfjax.agents import make_agent
    from lfjax.config import make_config
    from lfjax.envs import make_env
    from lfjax.kernels.replay import Transition

    base = dict(env="breakout", preset="cpu", layers=(8, 6, 6), dqn_layers=(16, 16), batch_size=16,
                num_envs=4, buffer_size=2000, max_grad_norm=1.0)
    for agent, extra in (("lf", {}), ("lf", dict(layer_update="vmap")), ("ad", {}), ("dqn", {})):
        env = make_env("breakout", 0.1, 0)
        one = make_agent(make_config(base, agent=agent, **extra), env)
        ks = jax.random.split(jax.random.key(1), 8)
        params = one.init(ks[0])
        b, s, d = 16, one.seq_len, env.obs_dim
        ctx = None if one.context_shape is None else jnp.abs(jax.random.normal(ks[7], (b, s, *one.context_shape)))
        batch = Transition(
            obs=jax.random.bernoulli(ks[1], 0.2, (b, s, d)).astype(jnp.uint8),
            action=jax.random.randint(ks[2], (b, s), 0, env.num_actions),
            reward=jax.random.normal(ks[3], (b, s)),
            terminated=jax.random.bernoulli(ks[4], 0.3, (b, s)),
            next_obs=jax.random.bernoulli(ks[5], 0.2, (b, s, d)).astype(jnp.uint8),
            is_first=jax.random.bernoulli(ks[6], 0.2, (b, s)),
            context=ctx,
        )
        target = jax.tree.map(lambda x: x * 0.9, params)
        whole, _, _ = one.update(params, target, one.init_opt(params), batch)
        for shards in (2, 1):  # 1: the same split without the all-reduce (must differ)
            ag = make_agent(make_config(base, agent=agent, data_shards=shards, **extra), env)
            got = on_two_shards(ag.update, (params, target, ag.init_opt(params), batch), (0, 0, 0, 1))
            print(agent, extra.get("layer_update", "-"), shards, *compare(got, whole))
"""


FIT_ON_SHARDS = """
    from lfjax.agents import make_agent
    from lfjax.config import make_config
    from lfjax.envs import make_env

    base = dict(env="breakout", preset="cpu", learner="pqn", layers=(8, 6, 6), dqn_layers=(16, 16),
                num_envs=4, max_grad_norm=1.0)
    for agent, extra in (("lf", {}), ("lf", dict(layer_update="vmap")), ("lf", dict(layer_update="loop")),
                         ("ad", {}), ("dqn", {})):
        env = make_env("breakout", 0.1, 0)
        one = make_agent(make_config(base, agent=agent, **extra), env)
        ks = jax.random.split(jax.random.key(2), 5)
        params = one.init(ks[0])
        b, d = 16, env.obs_dim
        obs = jax.random.bernoulli(ks[1], 0.2, (b, d)).astype(jnp.uint8)
        ctx = jax.tree.map(lambda x: jnp.abs(jax.random.normal(ks[2], (b, *x.shape))), one.init_context())
        a = jax.random.randint(ks[3], (b,), 0, env.num_actions)
        y = jax.random.normal(ks[4], (b, one.num_cells))
        whole, _, _ = one.fit(params, one.init_opt(params), obs, ctx, a, y)
        for shards in (2, 1):  # 1: the same split without the all-reduce (must differ)
            ag = make_agent(make_config(base, agent=agent, data_shards=shards, **extra), env)
            got = on_two_shards(ag.fit, (params, ag.init_opt(params), obs, ctx, a, y), (0, 0, 1, 1, 1, 1))
            print(agent, extra.get("layer_update", "-"), shards, *compare(got, whole))
"""


def test_a_pqn_fit_on_two_shards_is_the_whole_minibatchs_fit():
    # learner=pqn's step (Agent.fit): the shards' parts of a minibatch take the whole one's step
    # (one step of RAdam at lr 5e-4 moves a parameter ~1e-4 or less: hence the bounds,
    # measured 4e-10..4e-9 with the all-reduce and 3e-5..2e-4 without)
    rows = [line.split() for line in run_with_helpers(FIT_ON_SHARDS)]
    assert len(rows) == 10
    for agent, layout, shards, err, same in rows:
        if shards == "2":
            assert float(err) < 1e-7 and same == "True", (agent, layout, err, same)
        else:
            assert float(err) > 1e-5 and same == "False", (agent, layout, err, same)


def test_an_update_on_two_shards_is_the_whole_batchs_update():
    rows = [line.split() for line in run_with_helpers(UPDATE_ON_SHARDS)]
    assert len(rows) == 8
    for agent, layout, shards, err, same in rows:
        if shards == "2":  # the shards' mean gradient is the whole batch's: the same step, on both
            assert float(err) < 1e-5 and same == "True", (agent, layout, err, same)
        else:  # without it each shard steps on its half alone: the test can tell
            assert float(err) > 1e-4 and same == "False", (agent, layout, err, same)


DRIVEN = """
    from lfjax.config import make_config
    from lfjax.drivers import driver

    cfg = make_config(%r, data_shards=2, num_seeds=2)
    s = driver.setup(cfg)
    print("mesh", dict(s.layout.mesh.shape))
    straight = driver.drive(s, driver.initial(s))
    host = driver.to_host(s.layout, straight.state)
    print("envs", host.obs.shape[1], "replay", host.buffer_state.data.obs.shape[2])
    print("env_steps", int(host.env_steps[0]), s.trainer.shape.total_steps)
    print("replicas_equal", replicas_equal(straight.state.params))
    # the two shards' envs are their own (their keys folded with the shard's index)
    obs = np.asarray(host.buffer_state.data.obs)
    print("shards_differ", not np.array_equal(obs[:, :, :2], obs[:, :, 2:]))
    print("resume_exact", resumes_exactly(driver, s, host))
"""


def test_a_driven_run_on_two_shards_holds_one_set_of_parameters_and_resumes_exactly():
    out = dict(line.split(" ", 1) for line in run_with_helpers(DRIVEN % (TINY,)))
    assert out["mesh"] == "{'runs': 1, 'data': 2}"
    assert out["envs"].split() == ["4", "replay", "4"]  # the host sees the run's 4 envs, whole
    steps, total = out["env_steps"].split()
    assert steps == total  # the count is the run's, all shards' envs
    assert out["replicas_equal"] == "True"
    assert out["shards_differ"] == "True"
    assert out["resume_exact"] == "True"


EVAL_ON_SHARDS = """
    from lfjax.config import make_config
    from lfjax.drivers import driver
    from lfjax.learners.trainer import make_trainer, split_run_key

    # CartPole: its random starts give episodes of their own lengths (an untrained Breakout policy's last 6 steps each)
    for n in (4, 3):  # 3: the second shard's last episode is played and dropped
        s = driver.setup(make_config(%r, env="cartpole", eval_episodes=n, eval_max_steps=60, data_shards=2))
        c = driver.initial(s)
        got = driver.evaluate(s, c)
        # shard i's part: the one-device evaluation of ceil(n / 2) episodes on the key folded with i
        one = make_trainer(make_config(%r, env="cartpole", eval_episodes=-(-n // 2), eval_max_steps=60))
        params = jax.tree.map(lambda x: x[0], driver.to_host(s.layout, c.state).params)
        _, k_eval = split_run_key(jax.random.wrap_key_data(np.asarray(s.key_data)[0]))
        parts = [one.evaluate(params, jax.random.fold_in(k_eval, i)) for i in range(2)]
        want = jax.tree.map(lambda *x: np.concatenate(x, axis=-1)[..., :n], *parts)
        same = all(np.array_equal(g[0], w) for g, w in zip(got, want))
        differ = not np.array_equal(parts[0].lengths, parts[1].lengths)
        print(n, got.returns.shape[-1], got.greedy_returns.shape[-1], same, differ)
"""


def test_an_evaluation_on_two_shards_plays_each_shards_part_of_the_episodes():
    rows = [line.split() for line in run_with_helpers(EVAL_ON_SHARDS % (TINY, TINY))]
    assert rows == [["4", "4", "4", "True", "True"], ["3", "3", "3", "True", "True"]]


PQN = dict(
    env="breakout",
    learner="pqn",
    total_steps=40960,
    layers=(8, 6, 6),
    dqn_layers=(16, 16),
    num_envs=16,
    rollout_steps=8,
    num_minibatches=4,
    eval_episodes=2,
    eval_max_steps=100,
    progress=False,
)

PQN_DRIVEN = """
    from lfjax.config import make_config
    from lfjax.drivers import driver

    for agent in ("lf", "ad", "dqn"):
        s = driver.setup(make_config(%r, agent=agent, data_shards=2))
        straight = driver.drive(s, driver.initial(s))
        host = driver.to_host(s.layout, straight.state)
        obs = np.asarray(host.obs)  # [runs, envs, ...]: the two shards' envs are their own
        differ = not np.array_equal(obs[:, :8], obs[:, 8:])
        steps = int(host.env_steps[0]) == s.trainer.shape.total_steps
        exact = resumes_exactly(driver, s, host)
        print(agent, obs.shape[1], steps, replicas_equal(straight.state.params), differ, exact)
"""


def test_a_pqn_run_on_two_shards_holds_one_set_of_parameters_and_resumes_exactly():
    rows = [line.split() for line in run_with_helpers(PQN_DRIVEN % (PQN,))]
    assert [r[0] for r in rows] == ["lf", "ad", "dqn"]
    for agent, envs, steps, equal, differ, exact in rows:
        assert envs == "16" and steps == "True", (agent, envs, steps)  # the host sees the run, whole
        assert equal == "True" and differ == "True" and exact == "True", (agent, equal, differ, exact)


COLLECTIVES = r"""
    import re
    from lfjax.config import make_config
    from lfjax.drivers import driver

    KINDS = "all-reduce|all-gather|reduce-scatter|all-to-all|collective-permute"
    # the compiled chunk programs' collectives, per HLO computation: XLA CPU runs a
    # computation's independent collectives at once, which can starve (CI, 2026-12-17)
    for agent, over in (("lf", %r), ("dqn", %r), ("lf-pqn", %r), ("ad-pqn", %r)):
        s = driver.setup(make_config(over, agent=agent.split("-")[0], data_shards=2))
        c = driver.initial(s)
        for name in ("warmup_chunk", "train_chunk"):
            text = getattr(s.fns, name).lower(c.state, 0).compile().as_text()
            for comp in re.split(r"\n(?=\S)", text):  # a computation starts unindented
                ops = re.findall(rf" ({KINDS})(?:-start)?\(", comp)
                if ops:
                    print(agent, name, comp.split("(", 1)[0].split()[-1], len(ops))
"""


def test_no_chunk_program_has_two_collectives_that_could_run_at_once():
    rows = [line.split() for line in run_script(COLLECTIVES % (TINY, TINY, PQN, PQN))]
    assert rows, "no collective found: the check reads nothing"
    for agent in ("lf", "dqn", "lf-pqn", "ad-pqn"):
        mine = [r for r in rows if r[0] == agent]
        assert {r[1] for r in mine} == {"warmup_chunk", "train_chunk"}, rows  # both gather their stats
        assert all(r[3] == "1" for r in mine), rows


def test_the_cli_shards_one_seed_over_the_cpu_by_default(tmp_path):
    # No data_shards given: the CLI's auto splits a >= 2-core CPU for the one run
    n = 2 if len(os.sched_getaffinity(0)) >= 2 else 1
    args = [f"{k}={list(v) if isinstance(v, tuple) else v}" for k, v in TINY.items()]
    out = cli_check(cli_train([*args, f"out={tmp_path}"], cli_env()))  # one device to start with
    assert ("data_shards=2: each run's envs, replay and batch split over 2 devices" in out) == (n == 2)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["num_devices"] == n and summary["total_steps"] == 2996
    assert json.loads((tmp_path / "config.json").read_text())["data_shards"] == n


@pytest.mark.parametrize(
    "over, cpus, shards",
    [
        ({}, 2, 2),
        (dict(data_shards="auto"), 4, 2),
        ({}, 1, 1),  # one core: nothing to split over
        ({}, 0, 1),  # not a CPU backend
        (dict(data_shards=1), 2, 1),  # given: kept
        (dict(data_shards=4), 1, 4),
        (dict(num_seeds=2), 2, 1),  # the seeds fill the cores
        (dict(sweep=(("lr", (1e-4, 3e-4)),)), 2, 1),
        (dict(batch_size=15), 2, 1),  # 2 does not divide it
        (dict(env="lunar_lander"), 2, 1),  # host env
        (dict(env="cartpole", learner="pqn"), 2, 2),
        (dict(learner="pqn"), 2, 2),
        (dict(agent="ad"), 2, 1),  # slower on 2 shards (AUTO_UNSHARDED_AGENTS)
        (dict(agent="ad", learner="pqn"), 2, 1),
        (dict(agent="ad", data_shards=2), 2, 2),  # given: kept
        (dict(learner="pqn", num_minibatches=128), 2, 1),  # 4 envs x 32 steps: a shard holds 64 samples
    ],
)
def test_auto_data_shards_is_two_only_for_one_shardable_run_on_a_multicore_cpu(over, cpus, shards):
    resolved = resolve_data_shards(dict(TINY, **over), cpus)
    assert resolved["data_shards"] == shards
    assert make_config(resolved).data_shards == shards
    assert resolve_data_shards({"resume": "/x"}, 2) == {"resume": "/x"}  # its config.json decides


def test_auto_is_the_command_lines_and_a_bad_key_still_names_itself():
    assert parse_overrides(["data_shards=auto"]) == {"data_shards": "auto"}
    with pytest.raises(ConfigError, match="is the command line.s"):
        make_config(dict(TINY, data_shards="auto"))
    with pytest.raises(ConfigError, match="lr="):
        resolve_data_shards(dict(TINY, lr="x"), 2)


@pytest.mark.parametrize(
    "over, message",
    [
        (dict(data_shards=3), "data_shards=3 must divide num_envs=4 (each shard holds 1/3 of it)"),
        (dict(data_shards=2, batch_size=15), "data_shards=2 must divide batch_size=15"),
        (dict(data_shards=0), "data_shards=0: must be >= 1"),
        (
            dict(data_shards=2, learner="pqn", num_envs=4, rollout_steps=8, num_minibatches=32),
            "num_minibatches=32 must divide each data shard's rollout_steps*num_envs/2=16",
        ),
        (dict(data_shards=2, env="lunar_lander"), "is stepped on the host"),
    ],
)
def test_bad_data_shards_are_refused_in_one_line(over, message):
    with pytest.raises(ConfigError, match=None) as e:
        make_config(dict(TINY, **over))
    assert message in str(e.value) and "\n" not in str(e.value)


def test_too_few_devices_for_the_data_shards_is_a_clear_error():
    from lfjax.drivers import driver

    with pytest.raises(ConfigError) as e:
        driver.setup(make_config(TINY, data_shards=2))  # this process has one CPU device
    assert "data_shards=2: needs 2 devices, 1 visible (cpu)" in str(e.value)


def test_a_resumed_run_gets_its_data_shards_devices_from_its_config(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps(dict(make_config(TINY, data_shards=2).to_dict())))
    code = f"""
        import jax
        from lfjax.drivers.sharding import split_cpu_for_data_shards
        split_cpu_for_data_shards(["resume={tmp_path}", "progress=false"])
        print(len(jax.devices()))
    """
    assert run_script(code, devices=None) == ["2"]
    bad = 'from lfjax.drivers.sharding import split_cpu_for_data_shards as f; f(["resume=/nowhere"]); import jax\n'
    assert run_script(bad + "print(len(jax.devices()))", devices=None) == ["1"]  # left to the CLI's error
