"""gymnax's MinAtar against the original numpy MinAtar, under a uniform random policy.

``python -m experiments.env_check [games=asterix,breakout] [envs=16] [steps=4000] [seed=0]``

Both games are built by :func:`lfjax.envs.make_env` as every run builds them
(sticky actions 0.1, no episode cap): ``<game>`` on gymnax and
``gymnasium:MinAtar/<Game>-v1`` on the host. Each plays ``envs`` copies for
``steps`` vectorised steps of uniform random actions; the episodes that end are
counted. A random policy's return and episode length are a cheap check of the
games' dynamics (spawn rates, deaths, scoring): a large gap in either, in
standard errors, says the two games differ. It cannot show differences that only
a good policy reaches (later difficulty levels). Writes
``experiments/results/env-check.json``; needs the ``[gymnasium]`` extra.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from experiments.aggregate import mean_se
from experiments.definitions import MINATAR_GAMES
from lfjax import envs
from lfjax.config import parse_args, wants_help
from lfjax.env_names import numpy_minatar_id
from lfjax.errors import ConfigError

OUT = Path(__file__).parent / "results" / "env-check.json"
KEYS = {"games": str, "envs": int, "steps": int, "seed": int}


class EpisodeEnds(NamedTuple):
    done: jax.Array  # [T, E] an episode ended at this step
    return_: jax.Array  # [T, E] its return (where done)
    length: jax.Array  # [T, E] its length in steps (where done)


def episode_ends(r_t: jax.Array, done_t: jax.Array) -> EpisodeEnds:
    """Episodes' returns and lengths from a stream of ``E`` envs' rewards and ends
    (``[T, E]`` each; an env restarts after a step with ``done``). Episodes still
    running at ``T`` are not counted."""
    chex.assert_equal_shape([r_t, done_t])
    chex.assert_rank(r_t, 2)

    def body(carry, x):
        ret, length = carry
        r, d = x
        ret, length = ret + r, length + 1
        out = EpisodeEnds(d, ret, length)
        return (jnp.where(d, 0.0, ret), jnp.where(d, 0, length)), out

    e = r_t.shape[1]
    init = (jnp.zeros(e, jnp.float32), jnp.zeros(e, jnp.int32))
    return jax.lax.scan(body, init, (r_t.astype(jnp.float32), done_t))[1]


def play_random(name: str, num_envs: int, steps: int, key: jax.Array) -> dict:
    """Uniform random actions in ``num_envs`` copies of env ``name``: the returns and
    lengths of the episodes that ended, as numpy arrays."""
    spec = envs.make_env(name)
    k_reset, k_run = jax.random.split(key)

    @jax.jit
    def run(k_reset, k_run):
        _, state = envs.reset(spec, k_reset, num_envs)

        def body(state, k):
            k_act, k_env = jax.random.split(k)
            a = jax.random.randint(k_act, (num_envs,), 0, spec.num_actions)
            _, state, r, terminated, truncated, _ = envs.step(spec, k_env, state, a)
            return state, (r, terminated | truncated)

        _, (r, done) = jax.lax.scan(body, state, jax.random.split(k_run, steps))
        return episode_ends(r, done)

    ends = jax.tree.map(np.asarray, run(k_reset, k_run))
    return dict(returns=ends.return_[ends.done], lengths=ends.length[ends.done])


def summarise(x: np.ndarray) -> dict:
    mean, se = mean_se(x)
    return dict(n=len(x), mean=mean, se=se)


def gap_se(a: dict, b: dict) -> float:
    """``a``'s mean minus ``b``'s in pooled standard errors; 0 where both are the same
    constant (a random Breakout agent's returns can all be 0)."""
    diff, se = a["mean"] - b["mean"], float(np.hypot(a["se"], b["se"]))
    if se > 0:
        return diff / se
    return 0.0 if diff == 0 else float(np.copysign(np.inf, diff))


def compare(game: str, num_envs: int, steps: int, seed: int) -> dict:
    k_jax, k_np = jax.random.split(jax.random.fold_in(jax.random.key(seed), MINATAR_GAMES.index(game)))
    row = dict(game=game, envs=num_envs, steps=steps, seed=seed)
    for label, name, k in (("gymnax", game, k_jax), ("numpy", numpy_minatar_id(game), k_np)):
        played = play_random(name, num_envs, steps, k)
        if len(played["lengths"]) == 0:
            raise ConfigError(f"steps={steps}: no {game} episode ended on {label} in {steps} steps; give more steps")
        row[label] = dict(return_=summarise(played["returns"]), length=summarise(played["lengths"]))
    for what in ("return_", "length"):
        a, b = row["gymnax"][what], row["numpy"][what]
        row[f"{what}_gap_se"] = gap_se(a, b)
    return row


def table(rows: list[dict]) -> str:
    lines = [
        "| game | gymnax return | numpy return | gap (SE) | gymnax length | numpy length | gap (SE) | episodes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        g, n = r["gymnax"], r["numpy"]
        cells = [r["game"]]
        for what in ("return_", "length"):
            cells += [f"{g[what]['mean']:.3f} ± {g[what]['se']:.3f}", f"{n[what]['mean']:.3f} ± {n[what]['se']:.3f}"]
            cells.append(f"{r[what + '_gap_se']:+.1f}")
        cells.append(f"{g['length']['n']} / {n['length']['n']}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parse(argv: list[str]) -> dict:
    """The command's ``key=value`` arguments over the defaults, parsed as lfjax's commands parse theirs."""
    opts = {"games": ",".join(MINATAR_GAMES), "envs": 16, "steps": 4000, "seed": 0}
    opts.update(parse_args(argv, KEYS, "games=asterix envs=16 steps=4000"))
    games = opts["games"].split(",")
    bad = [g for g in games if g not in MINATAR_GAMES]
    if bad:
        raise ConfigError(f"games={opts['games']!r}: {', '.join(bad)} not a MinAtar game; choose from {MINATAR_GAMES}")
    for key in ("envs", "steps"):
        if opts[key] < 1:
            raise ConfigError(f"{key}={opts[key]}: must be >= 1")
    return dict(opts, games=games)


def main(argv: list[str] | None = None, out: Path = OUT) -> list[dict]:
    opts = parse(sys.argv[1:] if argv is None else argv)
    rows = [compare(g, opts["envs"], opts["steps"], opts["seed"]) for g in opts["games"]]
    print(table(rows))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1) + "\n")
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    if wants_help(sys.argv[1:]):
        print(__doc__)
        sys.exit(0)
    try:
        main()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
