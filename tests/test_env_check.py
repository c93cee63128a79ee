"""experiments.env_check: the episode accounting by hand, the comparison's plumbing
on both backends, and its argument errors."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import env_check
from lfjax.errors import ConfigError


def test_episode_ends_by_hand():
    # env 0: episodes of 2 steps (1+2) and 1 step (4); env 1: one of 3 steps, one still running
    r = jnp.array([[1.0, 0.0], [2.0, 5.0], [4.0, 1.0], [0.0, 7.0]])
    done = jnp.array([[False, False], [True, False], [True, True], [False, False]])
    ends = env_check.episode_ends(r, done)
    done_np = np.asarray(ends.done)
    got = sorted(zip(np.asarray(ends.return_)[done_np], np.asarray(ends.length)[done_np], strict=True))
    assert got == [(3.0, 2), (4.0, 1), (6.0, 3)]


def test_summarise_and_gap_by_hand():
    s = env_check.summarise(np.array([1.0, 2.0, 3.0, 6.0]))
    assert s["n"] == 4 and s["mean"] == 3.0
    assert s["se"] == pytest.approx(np.sqrt(14 / 3) / 2)
    assert env_check.gap_se(dict(mean=3.0, se=0.3), dict(mean=2.0, se=0.4)) == pytest.approx(2.0)
    zero = dict(mean=0.0, se=0.0)
    assert env_check.gap_se(zero, zero) == 0.0 and env_check.gap_se(dict(mean=1.0, se=0.0), zero) == np.inf


def test_gymnax_random_play_counts_episodes():
    played = env_check.play_random("breakout", 4, 200, jax.random.key(0))
    assert len(played["returns"]) == len(played["lengths"]) > 0
    assert (played["lengths"] >= 1).all() and (played["returns"] >= 0).all()


def test_compares_both_backends_and_writes_its_rows(tmp_path):
    pytest.importorskip("minatar", reason="minatar is not installed: pip install -e '.[gymnasium]'")
    out = tmp_path / "check.json"
    rows = env_check.main(["games=breakout", "envs=2", "steps=150"], out=out)
    assert json.loads(out.read_text()) == json.loads(json.dumps(rows))
    (row,) = rows
    assert row["gymnax"]["length"]["n"] > 0 and row["numpy"]["length"]["n"] > 0
    assert np.isfinite(row["length_gap_se"])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["games=pong"], "pong not a MinAtar game"),
        (["envs=0"], "envs=0: must be >= 1"),
        (["steps=x"], "steps='x': expected an integer"),
        (["episodes=3"], "unknown key 'episodes'.*; accepted keys: envs, games, seed, steps"),
        (["games"], "argument 'games' is not key=value"),
    ],
)
def test_bad_arguments_name_themselves(argv, message):
    with pytest.raises(ConfigError, match=message):
        env_check.parse(argv)
