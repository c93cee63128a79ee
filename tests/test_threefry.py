"""The command lines' unrolled threefry lowering on CPU (lfjax.drivers.threefry): the
same bits and the same run, without the rolled loops."""

import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = """
    import jax, jax.numpy as jnp, numpy as np
    from lfjax.config import make_config
    from lfjax.drivers import driver
    from lfjax.drivers.threefry import unroll_threefry_on_cpu

    def draws():
        # the draws a chunk makes, vmapped over keys as the seeds are
        keys = jax.random.split(jax.random.key(3), 4)
        f = jax.jit(jax.vmap(lambda k: (jax.random.randint(k, (16,), 0, 1000), jax.random.uniform(k, (5,)),
                                         jax.random.permutation(k, 64), jax.random.key_data(jax.random.split(k)))))
        loops = f.lower(keys).compile().as_text().count(" while(")
        return jax.tree.map(np.asarray, f(keys)), loops

    def run():
        cfg = make_config(env="breakout", total_steps=3000, layers=(8, 6, 6), num_envs=4, batch_size=16,
                          buffer_size=2000, learning_starts=500, progress=False, data_shards=1, num_seeds=2)
        s = driver.setup(cfg)
        return jax.tree.map(np.asarray, driver.to_host(s.layout, driver.drive(s, driver.initial(s)).state))

    (before, loops_before), run_before = draws(), run()
    print("in_effect", unroll_threefry_on_cpu())
    jax.clear_caches()
    (after, loops_after), run_after = draws(), run()
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    print("loops", loops_before, loops_after)
    print("same_draws", same(before, after))
    print("same_run", same(run_before, run_after))
"""


def test_unrolled_threefry_gives_the_same_bits_and_run_without_loops():
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(SCRIPT)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    got = dict(line.split(" ", 1) for line in out.stdout.strip().splitlines())
    assert got["in_effect"] == "True"
    before, after = map(int, got["loops"].split())
    assert before > 0 and after == 0, got  # the rolled lowering's loops, then none
    assert got["same_draws"] == "True" and got["same_run"] == "True"


def test_lfjax_threefry_rolled_keeps_jaxs_lowering():
    code = """
        import jax
        from lfjax.drivers.threefry import unroll_threefry_on_cpu
        f = jax.jit(lambda k: jax.random.uniform(k, (8,)))
        print(unroll_threefry_on_cpu(), f.lower(jax.random.key(0)).compile().as_text().count(" while("))
    """
    env = dict(os.environ, LFJAX_THREEFRY="rolled")
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    in_effect, loops = out.stdout.split()
    assert in_effect == "False" and int(loops) > 0


def test_threefry_ab_refuses_a_bad_row():
    from benchmarks.threefry_ab import parse_row

    assert parse_row("breakout:lf:pqn") == "breakout:lf:pqn"
    with pytest.raises(SystemExit, match="row 'breakout:lf'; accepted: ENV:AGENT:LEARNER"):
        parse_row("breakout:lf")
