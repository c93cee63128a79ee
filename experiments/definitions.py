"""The experiments: which runs make up ``minatar``, ``ablations`` and ``classic``.

A run is (budget, game, variant). Runs live in one store per budget,
``experiments/results/runs/<budget>/<game>-<variant>/``, shared between
experiments: the ablations' full ``lf`` on Seaquest *is* the ``minatar``
experiment's ``lf`` on Seaquest, trained once. Each run directory is an
ordinary ``python -m lfjax.train`` output (config.json, metrics.csv,
summary.json), with every seed of the run vmapped in one jit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lfjax.env_names import is_gymnasium, numpy_minatar_id

MINATAR_GAMES = ("breakout", "asterix", "freeway", "space_invaders", "seaquest")
# ``<game>_numpy``: the game on the original numpy MinAtar (``gymnasium:MinAtar/<Game>-v1``,
# stepped on the host), a label that names a run directory where the id cannot
NUMPY_SUFFIX = "_numpy"


def base_game(game: str) -> str:
    """The task a game label plays, as the paper's tables name it (``breakout_numpy``: ``breakout``)."""
    return game.removesuffix(NUMPY_SUFFIX)


def game_env(game: str) -> str:
    """The ``env=`` of a game label."""
    return numpy_minatar_id(base_game(game)) if game.endswith(NUMPY_SUFFIX) else game


CLASSIC_GAMES = ("cartpole", "acrobot", "mountain_car", "lunar_lander")
# the classic tasks gymnax steps; LunarLander (Box2D) is stepped on the host (lfjax.host_env)
GYMNAX_CLASSIC = tuple(g for g in CLASSIC_GAMES if not is_gymnasium(g))

# variant -> config overrides (on top of the budget's preset). The single cell's
# width is filled in by :func:`run_overrides`, which knows the preset and the env.
VARIANTS: dict[str, dict] = {
    "lf": dict(agent="lf"),
    "ad": dict(agent="ad"),
    "dqn": dict(agent="dqn"),
    "dqn_minatar": dict(agent="dqn_minatar"),
    "lf-nofwd": dict(agent="lf", forward_connections=False),
    "ad-nofwd": dict(agent="ad", forward_connections=False),
    # one cell with the full stack's parameter count (its width: matched_single_width)
    "lf-single": dict(agent="lf", single_cell=True),
    "ad-single": dict(agent="ad", single_cell=True),
    # the AD reference's context: re-run the network over the 10 steps before each sampled one
    "ad-burnin": dict(agent="ad", context="burn_in", context_len=10),
    # the replay-free learner (lfjax.learners.pqn) with PQN's settings (LEARNER_OVERRIDES)
    "lf-pqn": dict(agent="lf", learner="pqn"),
    "ad-pqn": dict(agent="ad", learner="pqn"),
    "dqn-pqn": dict(agent="dqn", learner="pqn"),
    # the ablations on the replay-free learner, where the full LF learns Asterix and Seaquest in 10M steps
    "lf-pqn-nofwd": dict(agent="lf", learner="pqn", forward_connections=False),
    "ad-pqn-nofwd": dict(agent="ad", learner="pqn", forward_connections=False),
    "lf-pqn-single": dict(agent="lf", learner="pqn", single_cell=True),
    "ad-pqn-single": dict(agent="ad", learner="pqn", single_cell=True),
}


def variant_learner(variant: str) -> str:
    return VARIANTS[variant].get("learner", "replay")


@dataclass(frozen=True)
class Budget:
    """How long each run is. ``steps`` may differ by experiment (classic is cheaper to learn)."""

    name: str
    preset: str
    num_seeds: int
    minatar_steps: int
    classic_steps: int
    extra: tuple[tuple[str, object], ...] = ()  # further overrides (the tiny budget's small sizes)
    checkpoints: int = 5  # full-state checkpoints per run (resume after a crash loses < 1/5)
    per_game_steps: tuple[tuple[str, int], ...] = ()  # a task whose budget differs from its family's
    # learner=pqn's steps (MinAtar, classic): PQN's own budgets (10M, 500k), whose envs
    # run 128 (32) at a time and whose updates are few per env step
    pqn_steps: tuple[int, int] = (10_000_000, 500_000)

    def steps_for(self, game: str, learner: str = "replay") -> int:
        game = base_game(game)
        if learner == "pqn":
            return self.pqn_steps[1] if game in CLASSIC_GAMES else self.pqn_steps[0]
        own = dict(self.per_game_steps)
        if game in own:
            return own[game]
        return self.classic_steps if game in CLASSIC_GAMES else self.minatar_steps


BUDGETS = {
    # What fits the 2-core machine: 3 seeds vmapped in one jit, 1M env steps per
    # MinAtar run (~1 h per (game, agent) for lf, see RESULTS.md for measured walls).
    # MountainCar at 400k: the paper's curve is still at ~-160 at 200k (the fidelity issue's budget).
    "cpu": Budget(
        "cpu",
        preset="cpu",
        num_seeds=3,
        minatar_steps=1_000_000,
        classic_steps=200_000,
        # LunarLander at 1M: the step count of the paper's curve (Appendix C) and of the target
        per_game_steps=(("mountain_car", 400_000), ("lunar_lander", 1_000_000)),
    ),
    # The paper's protocol, for a GPU: 5M steps (MinAtar), 1M (classic), 10 seeds.
    "paper": Budget("paper", preset="paper", num_seeds=10, minatar_steps=5_000_000, classic_steps=1_000_000),
    # A smoke size for tests: every code path, nothing learnt.
    "tiny": Budget(
        "tiny",
        preset="cpu",
        num_seeds=2,
        minatar_steps=3_000,
        classic_steps=3_000,
        extra=(
            ("layers", (8, 6, 6)),
            ("dqn_layers", (16, 16)),
            ("num_envs", 4),
            ("batch_size", 16),
            ("buffer_size", 2_000),
            ("learning_starts", 500),
            ("eval_episodes", 2),
            ("eval_max_steps", 200),
        ),
        checkpoints=2,
        pqn_steps=(3_000, 3_000),
    ),
}


@dataclass(frozen=True)
class Experiment:
    name: str
    games: tuple[str, ...]
    variants: tuple[str, ...]
    description: str
    per_cell_games: tuple[str, ...] = ()  # games of the per-cell (each cell alone) figure
    # at least this many seeds, whatever the budget's (a run with more than the budget's
    # is its own run, ``<game>-<variant>-<n>seeds``: not shared with other experiments)
    min_seeds: int = 0
    # evaluations along each run (``eval_every`` = steps / eval_points; evals.csv), 0: none
    eval_points: int = 0
    # the experiment whose runs of the same game and agent (on the other learner) the
    # report sets beside this one's, with each one's wall: "": none
    beside: str = ""
    # the full variants whose heads the per-cell figures draw (the first: the per-cell figure's)
    heads: tuple[str, ...] = ("lf", "ad")
    # judge the paper's claims: each of ``heads`` against its ``-nofwd`` and ``-single``
    claims: bool = False
    # (variant, fraction of the budget's steps) for a variant trained for fewer steps than
    # the budget's: its runs are their own (``-<steps>`` in the name), not shared
    steps_scale: tuple[tuple[str, float], ...] = ()

    def steps_for(self, game: str, variant: str, budget: str) -> int:
        """The env steps of ``variant``'s run on ``game`` at ``budget`` (before the log interval's rounding)."""
        full = BUDGETS[budget].steps_for(game, variant_learner(variant))
        return int(full * dict(self.steps_scale).get(variant, 1.0))

    @property
    def learner(self) -> str:
        """Its variants' learner (one for all: the budget's steps and the paper's columns follow it)."""
        (learner,) = {variant_learner(v) for v in self.variants}
        return learner


EXPERIMENTS = {
    "minatar": Experiment(
        "minatar",
        MINATAR_GAMES,
        ("lf", "ad", "dqn", "dqn_minatar"),
        "All five MinAtar games x {lf, ad, dqn, dqn_minatar}",
        per_cell_games=("breakout", "asterix"),
    ),
    "ablations": Experiment(
        "ablations",
        ("seaquest", "asterix"),
        ("lf", "lf-nofwd", "lf-single", "ad", "ad-nofwd", "ad-single"),
        "Forward connections off and a single cell (as many parameters as the stack), for lf and ad, on Seaquest"
        " and Asterix; every head evaluated at 5 points along each run",
        per_cell_games=("seaquest", "asterix"),
        min_seeds=5,  # the fidelity issue's 3 cannot tell these differences from noise
        eval_points=5,
        claims=True,
    ),
    "ablations-pqn": Experiment(
        "ablations-pqn",
        ("seaquest", "asterix"),
        ("lf-pqn", "lf-pqn-nofwd", "lf-pqn-single", "ad-pqn", "ad-pqn-nofwd", "ad-pqn-single"),
        "The ablations on the replay-free learner, LF's at its 10M steps and AD's at the paper's 5M (AD's update"
        " costs ~5x LF's): at the cpu budget's 1M replay steps the full LF is still at ~1 on both games (nothing"
        " for an ablation to lose), on PQN's 10M it learns them; every head evaluated at 5 points along each run",
        per_cell_games=("seaquest", "asterix"),
        min_seeds=5,
        eval_points=5,
        heads=("lf-pqn", "ad-pqn"),
        claims=True,
        # AD at the paper's 5M MinAtar steps: its update costs ~5x LF's (8 heads reading the whole
        # observation in every cell, MAC-bound: benchmarks/results/2026-12-23-vm-chunk-trace-ad-pqn-seaquest.md),
        # 3.4 h per 5-seed run at 10M on the 2-core machine; each claim compares one agent's variants
        # at one budget, so AD's verdicts compare like with like at its 5M and LF's at its 10M
        steps_scale=(("ad-pqn", 0.5), ("ad-pqn-nofwd", 0.5), ("ad-pqn-single", 0.5)),
    ),
    "classic": Experiment(
        "classic",
        CLASSIC_GAMES,
        ("lf", "ad", "dqn"),
        "CartPole, Acrobot, MountainCar, LunarLander (Gymnasium's, stepped on the host) x {lf, ad, dqn}",
    ),
    "pqn": Experiment(
        "pqn",
        MINATAR_GAMES,
        ("lf-pqn", "ad-pqn", "dqn-pqn"),
        "The replay-free learner (`learner=pqn`: PQN's MinAtar settings, 128 envs x 32 steps, Q(lambda) per cell,"
        " no replay, no target network) on the five games x {lf, ad, the matched MLP}, at PQN's 10M steps. The"
        " paper's columns are its replay AD and DQN at their full 5M steps (the replay-free learner's target);"
        " gymnax PPO at 10M beside them",
        beside="minatar",
    ),
    "pqn-classic": Experiment(
        "pqn-classic",
        GYMNAX_CLASSIC,
        ("lf-pqn", "ad-pqn", "dqn-pqn"),
        "The replay-free learner on classic control (PQN's CartPole settings: 32 envs x 64 steps, 500k steps)"
        " x {lf, ad, the matched MLP}; the paper's columns are its replay curves at 1M steps",
        beside="classic",
    ),
    "numpy-minatar": Experiment(
        "numpy-minatar",
        ("breakout", "breakout" + NUMPY_SUFFIX),
        ("lf",),
        "LF at the cpu preset on gymnax's Breakout and on the original numpy MinAtar's"
        " (`gymnasium:MinAtar/Breakout-v1`, stepped on the host), the same seeds and steps: does lfjax's"
        " gymnax game train as the original does, and what does the host env cost",
    ),
    "context": Experiment(
        "context",
        ("asterix", "breakout"),
        ("ad", "ad-burnin"),
        "AD with stored activations (the MinAtar cpu preset's context) against the reference's burn-in of 10"
        " steps, on two MinAtar games, 5 seeds: the return side by side (the wall time of each run in its row)."
        " Classic control is not here: its cpu preset reads no context (FINDINGS s.3)",
        min_seeds=5,
    ),
}


@dataclass(frozen=True)
class RunSpec:
    game: str
    variant: str
    budget: str
    seeds: int = 0  # more than the budget's (Experiment.min_seeds); 0: the budget's
    eval_points: int = 0
    steps: int = 0  # other than the budget's (Experiment.steps_scale); 0: the budget's

    @property
    def name(self) -> str:
        return (
            f"{self.game}-{self.variant}"
            + (f"-{self.seeds}seeds" if self.seeds else "")
            + (f"-{short_steps(self.steps)}" if self.steps else "")
        )


def short_steps(n: int) -> str:
    """``5000000`` -> ``5M``, ``1500`` -> ``1500``: a step count as a run name's suffix."""
    for unit, size in (("M", 1_000_000), ("k", 1_000)):
        if n % size == 0:
            return f"{n // size}{unit}"
    return str(n)


def run_dir(root: Path, spec: RunSpec) -> Path:
    """Where a run lives in the store under ``root`` (shared by every experiment that has it)."""
    return Path(root) / "runs" / spec.budget / spec.name


def runs_of(experiment: str, budget: str, games=None, variants=None) -> list[RunSpec]:
    """The runs of an experiment, optionally only some games / variants (checked)."""
    exp = EXPERIMENTS[experiment]
    for label, chosen, allowed in (("games", games, exp.games), ("agents", variants, exp.variants)):
        bad = sorted(set(chosen or ()) - set(allowed))
        if bad:
            raise ValueError(f"{label}={','.join(bad)} not in experiment {experiment!r}; accepted: {','.join(allowed)}")
    seeds = exp.min_seeds if exp.min_seeds > BUDGETS[budget].num_seeds else 0
    b = BUDGETS[budget]

    def steps(g: str, v: str) -> int:
        n = exp.steps_for(g, v, budget)
        return 0 if n == b.steps_for(g, variant_learner(v)) else n

    return [
        RunSpec(g, v, budget, seeds, exp.eval_points, steps(g, v))
        for g in exp.games
        if not games or g in games
        for v in exp.variants
        if not variants or v in variants
    ]


def run_overrides(spec: RunSpec, single_width: bool = True) -> dict:
    """The ``lfjax.config`` overrides of one run.

    ``single_width=False`` leaves a single-cell variant at the stack's layers: the
    width that matches the stack's parameter count needs the env's shapes, and
    importing the envs (gymnax) starts the XLA backend, after which the CPU can no
    longer be split into devices (``experiments.run`` counts the runs first, with this).
    """
    from lfjax.config import make_config

    b = BUDGETS[spec.budget]
    over = dict(VARIANTS[spec.variant])
    single = over.pop("single_cell", False)
    steps = spec.steps or b.steps_for(spec.game, variant_learner(spec.variant))
    num_seeds = spec.seeds or b.num_seeds
    over.update(env=game_env(spec.game), preset=b.preset, total_steps=steps, num_seeds=num_seeds, progress=False)
    over.update(dict(b.extra))
    if over["agent"] == "dqn_minatar":  # its own net and one env: the tiny sizes do not apply
        for k in ("layers", "dqn_layers", "num_envs"):
            over.pop(k, None)
    if single and single_width:
        over["layers"] = (matched_single_width(make_config(over)),)
    over["checkpoint_every"] = max(1, steps // b.checkpoints)
    if spec.eval_points:
        over["eval_every"] = steps // spec.eval_points
    return over


def matched_single_width(cfg) -> int:
    """The width W of one cell whose parameter count is nearest the stack ``cfg.layers``'s
    (same agent, same cell wiring, same env): the single-cell ablation then tests depth
    at equal capacity, not a smaller net. The smaller W on a tie."""
    from lfjax.agents.accounting import lf_accounting
    from lfjax.config import make_config
    from lfjax.envs import make_env

    env = make_env(cfg.env, cfg.sticky_prob, cfg.max_episode_steps)

    def params(w: int) -> int:
        return lf_accounting(make_config(cfg.to_dict(), layers=(w,)), env.obs_dim, env.num_actions).num_params

    target = lf_accounting(cfg, env.obs_dim, env.num_actions).num_params
    lo, hi = 1, sum(cfg.layers)
    while params(hi) < target:  # a single cell grows slower than the stack: widen the bracket
        hi *= 2
    while hi - lo > 1:  # params(lo) < target <= params(hi); the count grows with W
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if params(mid) < target else (lo, mid)
    return lo if target - params(lo) <= params(hi) - target else hi
