"""The chunk driver on its own: stepping, the hooks' calls, donation (the CLI's use is in test_cli, test_resume)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfjax.drivers import driver
from tests.helpers import tiny_cfg

TINY = dict(  # on top of tests.helpers.tiny_cfg
    total_steps=3000,
    learning_starts=1000,
    layers=(16, 8),
    batch_size=16,
    buffer_size=2000,
    log_interval=1000,
    num_seeds=2,
)


class Rows:
    """A metrics sink that records what the driver hands it."""

    def __init__(self):
        self.env_steps, self.closed = [], False

    def write(self, m, labels):
        assert len(labels) == 2
        self.env_steps.append(np.asarray(m.env_steps)[:2].tolist())

    def close(self):
        self.closed = True


@pytest.fixture(scope="module")
def tiny():
    return driver.setup(tiny_cfg(**TINY))


def test_drive_calls_the_hooks_per_chunk_and_equals_stepping(tiny):
    shape = tiny.trainer.shape
    assert (shape.warmup_chunks, shape.num_chunks) == (1, 3)
    rows, guarded = Rows(), []
    hooks = driver.Hooks(guard=lambda m, params, step, labels: guarded.append(step), rows=rows)
    end = driver.drive(tiny, driver.initial(tiny), hooks)
    assert end.chunk == shape.num_chunks
    assert rows.env_steps == [[1000, 1000], [2000, 2000], [3000, 3000]] and rows.closed
    assert guarded == [2000, 3000]  # train chunks only: the warm-up has no loss yet

    carry = driver.warm_up(tiny, driver.initial(tiny))
    assert carry.chunk == shape.warmup_chunks
    while carry.chunk < shape.num_chunks:
        carry, _ = driver.step(tiny, carry)
    for a, b in zip(jax.tree.leaves(end.state.params), jax.tree.leaves(carry.state.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_chunk_is_dispatched_only_once_the_one_before_has_finished():
    # Stepping without looking at the results let XLA CPU queue programs until a
    # data-sharded run deadlocked (driver.step); the train chunk is compiled first,
    # so the next call's wait is the only thing that can make the first's state ready.
    # Not donated, so that the first chunk's state, what the wait is on, can still be
    # read after the next call (its metrics, read here before, were once seen not yet
    # ready when the state was: CI under load, 2026-12-20)
    s = driver.setup(tiny_cfg(**dict(TINY, total_steps=5000)), donate=False)
    carry, _ = driver.step(s, driver.warm_up(s, driver.initial(s)))
    carry, _ = driver.step(s, carry)

    def arrays(state):
        return [
            jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
            for x in jax.tree.leaves(state)
        ]

    first = carry.state
    assert not all(x.is_ready() for x in arrays(first))  # the call itself does not wait
    carry, _ = driver.step(s, carry)
    assert all(x.is_ready() for x in arrays(first))


def test_the_guard_stops_the_run_and_closes_the_rows(tiny):
    from lfjax.errors import Diverged

    def diverge(m, params, step, labels):
        raise Diverged(f"diverged at env step {step}")

    rows = Rows()
    with pytest.raises(Diverged, match="env step 2000"):
        driver.drive(tiny, driver.initial(tiny), driver.Hooks(guard=diverge, rows=rows))
    assert rows.env_steps == [[1000, 1000]] and rows.closed  # the diverged chunk's rows are not written


def test_a_chunk_consumes_its_state_unless_donation_is_off(tiny):
    first = driver.initial(tiny)
    driver.step(tiny, first)
    assert all(x.is_deleted() for x in jax.tree.leaves(first.state.params))
    kept = driver.setup(tiny.cfg, donate=False)  # the benchmarks' side-by-side row
    first = driver.initial(kept)
    driver.step(kept, first)
    assert not any(x.is_deleted() for x in jax.tree.leaves(first.state))
