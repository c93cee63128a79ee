"""The paper's numbers, read off its figures (approximate), with where each comes from.

The paper's curves are *training-episode returns* with epsilon at its floor
(0.01), not a separate evaluation: compare them with ``train_return`` in
``summary.json`` (the training episodes of the last 5% of steps), at the same
step count. ``final_return`` (epsilon 0.05 after training, the reference's
``evaluate_policy``) is a different metric and is shown beside it, never
against it.
"""

from __future__ import annotations

from typing import NamedTuple


class Reference(NamedTuple):
    ad: float | None  # the paper's AD
    dqn: float | None  # the paper's backprop DQN (classic control: CleanRL's DQN, as the paper plots it)
    minatar_dqn: float | None  # the MinAtar paper's DQN (its README learning curves)
    source: str


_FIG4 = "paper Fig. 4 (MinAtar, 10 seeds), read at this step; MinAtar DQN: its README learning curves"
_FIG8 = "paper Fig. 8 (classic control, beside CleanRL's DQN), read at this step"

# (task, env steps) -> the published values at that step count (DESIGN 1.5).
AT_STEPS: dict[tuple[str, int], Reference] = {
    ("breakout", 1_000_000): Reference(10.0, 8.0, 9.0, _FIG4),
    ("freeway", 1_000_000): Reference(48.0, 48.0, 47.0, _FIG4),
    ("asterix", 1_000_000): Reference(12.0, 3.0, 7.5, _FIG4 + " (MinAtar DQN ~5-10: 7.5 is the middle)"),
    ("seaquest", 1_000_000): Reference(2.0, 2.0, 1.0, _FIG4),
    ("space_invaders", 1_000_000): Reference(35.0, 30.0, 30.0, _FIG4),
    ("breakout", 5_000_000): Reference(28.0, 33.0, 10.0, "paper Fig. 4 at 5M; MinAtar paper's DQN at 5M"),
    ("freeway", 5_000_000): Reference(57.0, 56.0, 50.0, "paper Fig. 4 at 5M; MinAtar paper's DQN at 5M"),
    ("seaquest", 5_000_000): Reference(43.0, 47.0, 20.0, "paper Fig. 4 at 5M; MinAtar paper's DQN at 5M"),
    ("asterix", 5_000_000): Reference(22.0, 17.0, 17.0, "paper Fig. 4 at 5M; MinAtar paper's DQN at 5M"),
    ("space_invaders", 5_000_000): Reference(138.0, 220.0, 43.0, "paper Fig. 4 at 5M; MinAtar paper's DQN at 5M"),
    ("cartpole", 200_000): Reference(450.0, 250.0, None, _FIG8),
    ("acrobot", 200_000): Reference(-85.0, -90.0, None, _FIG8),
    ("mountain_car", 200_000): Reference(-160.0, -190.0, None, _FIG8),
    ("mountain_car", 400_000): Reference(-115.0, -150.0, None, _FIG8),
    ("lunar_lander", 1_000_000): Reference(
        250.0, 230.0, None, "paper Appendix C (LunarLander, beside CleanRL's DQN), at 1M"
    ),
    ("cartpole", 1_000_000): Reference(500.0, None, None, "paper Fig. 8 at 1M"),
    ("acrobot", 1_000_000): Reference(-70.0, None, None, "paper Fig. 8 at 1M"),
    ("mountain_car", 1_000_000): Reference(-108.0, None, None, "paper Fig. 8 at 1M"),
}

# PPO on gymnax's MinAtar at 10M steps (gymnax's baselines), the replay-free learner's other
# reference (there is no Seaquest value there)
GYMNAX_PPO_10M = {"asterix": 15.0, "breakout": 28.0, "freeway": 58.0, "space_invaders": 131.0}

# The fidelity issue's targets, on the paper's metric at the cpu budget: lf/ad at least the
# paper's AD at that step count; dqn and dqn_minatar at least the MinAtar DQN; classic
# control for lf, ad and dqn at these floors.
# LunarLander: the issue asks 200 of lf and ad at 1M (the paper's AD ~250).
CLASSIC_TARGETS = {"cartpole": 450.0, "acrobot": -90.0, "mountain_car": -130.0, "lunar_lander": 200.0}


def reference(task: str, steps: int) -> Reference | None:
    """The published values at exactly this step count, or None if none was read there."""
    return AT_STEPS.get((task, steps))


def full_budget(task: str) -> int:
    """The paper's own step count: 5M on MinAtar, 1M on classic control."""
    return 1_000_000 if task in CLASSIC_TARGETS else 5_000_000


def reference_steps(task: str, steps: int, learner: str = "replay") -> int:
    """Where the paper is read for a run of ``steps``: the replay learner at the same step
    count; the replay-free learner (PQN's budget, 10M) at the paper's full budget."""
    return full_budget(task) if learner == "pqn" else steps


def reference_for(task: str, steps: int, learner: str = "replay") -> Reference | None:
    """The published values a run of ``learner`` is set beside (:func:`reference_steps`)."""
    return reference(task, reference_steps(task, steps, learner))


def target(task: str, steps: int, agent: str, learner: str = "replay") -> float | None:
    """The return asked of ``agent`` on ``task`` at ``steps`` (paper's metric): the fidelity
    issue's for the replay learner; for ``learner=pqn`` (lf, ad), the paper's AD at 5M."""
    if learner == "pqn":
        if task in CLASSIC_TARGETS:
            return CLASSIC_TARGETS[task] if agent in ("lf", "ad") else None
        ref = reference_for(task, steps, learner)
        return ref.ad if ref is not None and agent in ("lf", "ad") else None
    if task in CLASSIC_TARGETS:
        return CLASSIC_TARGETS[task] if agent in ("lf", "ad", "dqn") else None
    ref = reference(task, steps)
    if ref is None:
        return None
    if agent in ("lf", "ad"):
        return ref.ad
    if agent in ("dqn", "dqn_minatar"):
        return ref.minatar_dqn
    return None


def paper_ad(game: str, steps: int | None = None) -> float | None:
    """The paper's AD value at ``steps`` (default: its full budget, 5M MinAtar / 1M classic)."""
    if steps is None:
        steps = full_budget(game)
    ref = reference(game, steps)
    return None if ref is None else ref.ad
