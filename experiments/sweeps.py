"""Named diagnostic sweeps: ``python -m experiments.sweeps NAME [RUN ...]``, ``... report``.

A sweep is a set of single ``lfjax.train`` runs that differ in a few settings
from a common base: the Asterix diagnosis, the stability study, the search
behind the classic-control preset. Each run writes an ordinary run directory
``experiments/results/<sweep>/<run>/``; a finished run (``summary.json``) is
skipped, an interrupted one resumes from its checkpoint, a diverged one is
recorded (``diverged.json``) and not rerun. ``report`` writes
``experiments/SWEEPS.md`` from whatever runs exist.

Every run here is one command anyone can rerun; the table gives the exact
overrides next to the results. ``cpu_devices=auto|N`` and ``time_limit=90m``
among the arguments: as in ``experiments.run`` (each run's seeds sharded over
that many CPU devices; the command ends after that much wall time as kill -TERM
ends it, the running run checkpointed).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments.aggregate import cell_heads, difference

ROOT = Path(__file__).resolve().parent / "results"
MD = Path(__file__).resolve().parent / "SWEEPS.md"


@dataclass(frozen=True)
class Sweep:
    name: str
    question: str
    base: dict
    runs: dict  # run name -> overrides on top of base
    curve_at: tuple[int, ...] = ()  # env steps the report reads the training return at; () = 25/50/75/100%
    # a finished run directory under results/ that every run is set against in the report
    # (its seeds, steps and settings but the overrides): differences with their intervals
    against: str = ""


# dqn_minatar's own settings, for moving the matched MLP DQN onto them one at a time
_MINATAR_SCHEDULE = dict(num_envs=1, batch_size=32, train_every=1, target_update_every=1000, buffer_size=100_000)
_MINATAR_OPT = dict(optimizer="rmsprop", lr=2.5e-4, loss="huber")
# the AD reference's context: the stack re-run over the 10 steps before each sample
_BURN_IN = dict(context="burn_in", context_len=10)
# the MinAtar cpu preset's exploration before session 14 (epsilon over 10% of the run; the
# preset now anneals over half): pinned in the sweeps run under it, so that a run not made
# yet is comparable with the ones made
_EPS_BEFORE_S14 = dict(eps_fraction=0.1)

# ablations-pqn's Asterix settings (5 seeds, 10M steps, an evaluation every 2M), for the
# sweeps that take its runs apart
_ASTERIX_PQN = dict(
    env="asterix",
    agent="lf",
    learner="pqn",
    preset="cpu",
    total_steps=10_000_000,
    num_seeds=5,
    checkpoint_every=2_000_000,
    eval_every=2_000_000,
)
# the run those sweeps change: ablations-pqn's full LF on Asterix (experiments.run ablations-pqn)
_ASTERIX_PQN_RUN = "runs/cpu/asterix-lf-pqn-5seeds"

SWEEPS = {
    "asterix": Sweep(
        "asterix",
        "Why the cpu preset does not learn Asterix while dqn_minatar does, in the same harness: move the "
        "settings one at a time between the two.",
        dict(env="asterix", total_steps=1_000_000, num_seeds=2, checkpoint_every=250_000, **_EPS_BEFORE_S14),
        {
            # control: dqn_minatar with its own preset (1 env, batch 32 every step, target 1000, RMSprop, Huber)
            "conv-minatar": dict(agent="dqn_minatar"),
            # dqn_minatar's conv net on the cpu preset's schedule (16 envs, batch 128 every 4 steps,
            # target every 4000, replay 200k), its own optimiser, loss and eps floor
            "conv-cpu-schedule": dict(
                agent="dqn_minatar",
                num_envs=16,
                batch_size=128,
                train_every=4,
                target_update_every=4000,
                buffer_size=200_000,
                learning_starts=20_000,
            ),
            # the matched MLP DQN on everything of dqn_minatar's but the network
            "mlp-minatar-settings": dict(
                agent="dqn",
                **_MINATAR_SCHEDULE,
                **_MINATAR_OPT,
                learning_starts=5000,
                eps_end=0.1,
                double_q=False,
                layer_update="loop",
            ),
            # the cpu schedule's 16 envs, but dqn_minatar's updates: batch 32 every env step, target every 1000
            "conv-16envs": dict(
                agent="dqn_minatar", num_envs=16, train_every=1, buffer_size=200_000, learning_starts=20_000
            ),
            # the cpu schedule with dqn_minatar's target period (1000 env steps)
            "conv-cpu-schedule-target1000": dict(
                agent="dqn_minatar",
                num_envs=16,
                batch_size=128,
                train_every=4,
                target_update_every=1000,
                buffer_size=200_000,
                learning_starts=20_000,
            ),
            "mlp-cpu": dict(agent="dqn"),
            "lf-cpu": dict(agent="lf", layer_norm=False),  # the v1 cpu preset's cell
            # LayerNorm in every LF cell (AD's normalisation; PQN's MLPs learn MinAtar with it)
            "lf-cpu-layernorm": dict(agent="lf", layer_norm=True),
            # and dqn_minatar's update count: batch 32 every env step (16 updates per vectorised step)
            "lf-cpu-layernorm-updates": dict(
                agent="lf", layer_norm=True, batch_size=32, train_every=1, target_update_every=1000
            ),
            "mlp-cpu-layernorm": dict(agent="dqn", layer_norm=True),
            "ad-cpu": dict(agent="ad"),
            # the AD reference's replay ratio: batch 512 every 2 env steps (256 samples per env
            # step, 8x the cpu preset's; 8 updates per vectorised step of 16 envs), target every 1000
            "lf-ref-ratio": dict(agent="lf", layer_norm=True, batch_size=512, train_every=2, target_update_every=1000),
            # the cpu schedule with Q = <w, h>/sqrt(W) (ref-ratio sweep: the fresh LayerNorm cell's spread of Q)
            "lf-cpu-scaled-q": dict(agent="lf", layer_norm=True, scaled_q=True),
            # and dqn_minatar's update count (lf-cpu-layernorm-updates with scaled_q)
            "lf-updates-scaled-q": dict(
                agent="lf", layer_norm=True, scaled_q=True, batch_size=32, train_every=1, target_update_every=1000
            ),
            # the cpu preset (lf-cpu-scaled-q) with the context by burn-in, as the AD reference: the
            # stored context is on average 25k updates old here, and removing it lifted CartPole to
            # the paper's (classic-context, FINDINGS s.3)
            "lf-burnin": dict(agent="lf", **_BURN_IN),
            # AD's cpu preset (ad-cpu) with burn-in: the classic preset's context, where ad met CartPole
            "ad-burnin": dict(agent="ad", **_BURN_IN),
            # the paper's ablation: no forward connections, so no context to go stale
            "lf-noforward": dict(agent="lf", forward_connections=False),
            # ad-burnin at more updates per env step: the conv net learns Asterix at dqn_minatar's
            # update count and not on the cpu schedule (conv-16envs against conv-cpu-schedule).
            # lf's cpu schedule (batch 128 every 4 env steps: 2x ad-burnin's updates and samples)
            "ad-burnin-te4": dict(agent="ad", **_BURN_IN, train_every=4),
            # and 4x ad-burnin's updates at the same samples per env step (batch 32 every 2)
            "ad-burnin-b32-te2": dict(agent="ad", **_BURN_IN, batch_size=32, train_every=2, target_update_every=1000),
            # ad-cpu (the stored context: burn-in's gain was within seed noise at 2x the cost) one
            # setting at a time toward the AD reference's released script. Its target copy every
            # 1000 env steps (125 updates per target period here, against ad-cpu's 500): more updates
            # per target period raised every cell's Q and lowered the return (ad-burnin-te4)
            "ad-cpu-target1000": dict(agent="ad", target_update_every=1000),
            # its widths (~2.2x the MACs per sample of the cpu preset's [64, 48, 48])
            "ad-cpu-wide": dict(agent="ad", layers=(128, 96, 96)),
            # epsilon annealed over 500k env steps: the schedule the paper's 5M-step curves had at
            # 1M (10% of 5M), where ours reaches its floor at 120k
            "ad-cpu-eps500k": dict(agent="ad", eps_fraction=0.5),
            # the matrix's asterix-ad (the cpu preset today: epsilon over half the run, 5.8 at 1M) at
            # the AD reference's widths: the one setting of the reference's network not yet moved
            "ad-cpu-eps500k-wide": dict(agent="ad", eps_fraction=0.5, layers=(128, 96, 96)),
            # the matrix's asterix-ad at 4x the updates per env step with the same samples per env
            # step (batch 32 every 2 env steps, a target copy every 1000: 500 updates per target
            # period, as the matrix's). The conv net learns Asterix at dqn_minatar's update count and
            # not at the cpu schedule's (conv-16envs against conv-cpu-schedule); for AD the update
            # count alone has not been moved (ad-burnin-te4 also doubled the updates per target period)
            "ad-cpu-eps500k-b32-te2": dict(
                agent="ad", eps_fraction=0.5, batch_size=32, train_every=2, target_update_every=1000
            ),
            # the matrix's asterix-lf (today's preset: scaled Q, epsilon over half the run; 0.8, at
            # random, on all 3 seeds) at the AD reference's replay ratio: batch 512 every 2 env steps
            # (256 samples per env step, 8x the preset's), a target copy every 1000 (500 updates per
            # target period). lf-ref-ratio ran it before scaled Q and its bottom cell's Q ran away by
            # 100k; with scaled Q (ref-ratio/lf-scaled-q) it stayed bounded to 150k, where Asterix
            # cannot yet tell a learner. One seed: ~70-90 min alone, one session's lane; the matrix's
            # three seeds all sit at 0.8-0.9, so one seed that leaves random is a signal
            "lf-cpu-eps500k-ref-ratio": dict(
                agent="lf", eps_fraction=0.5, batch_size=512, train_every=2, target_update_every=1000, num_seeds=1
            ),
            # the same with epsilon at its floor by 120k (the base's 0.1): at the reference's ratio a
            # long anneal runs the bottom cell's Q away (slow-anneal), a short one held it at ~3.5 to
            # 150k (ref-ratio/lf-scaled-q); does the bounded cell then learn Asterix by 1M? One seed
            "lf-cpu-eps100k-ref-ratio": dict(
                agent="lf", batch_size=512, train_every=2, target_update_every=1000, num_seeds=1
            ),
            # AD's cell at the reference's ratio under the short anneal (its long one, slow-anneal/ad,
            # ran every cell away by 90k): ~100 env steps/s alone, so a session's lane gives ~300k;
            # the checkpoint every 100k keeps each finished 100k of a stopped run within its session
            "ad-cpu-eps100k-ref-ratio": dict(
                agent="ad",
                batch_size=512,
                train_every=2,
                target_update_every=1000,
                num_seeds=1,
                checkpoint_every=100_000,
            ),
        },
        curve_at=(100_000, 200_000, 300_000, 400_000, 500_000, 600_000, 1_000_000),
    ),
    "ref-ratio": Sweep(
        "ref-ratio",
        "What bounds the bottom cell's Q at the AD reference's replay ratio on Asterix (asterix/lf-ref-ratio: "
        "cell 0's mean Q 10 -> 233 by 100k while the return stayed at random, cell 2 bounded): the context "
        "(forward connections), the scale of a fresh LayerNorm cell's Q (scaled_q), the missing gradient "
        "clipping, or the target period? Runs to 150k: the runaway shows by 50-70k (FINDINGS s.1).",
        dict(
            env="asterix",
            agent="lf",
            total_steps=150_000,
            num_seeds=2,
            checkpoint_every=50_000,
            layer_norm=True,
            batch_size=512,
            train_every=2,
            target_update_every=1000,
            **_EPS_BEFORE_S14,
        ),
        {
            "lf-nofwd": dict(forward_connections=False),  # no context at all
            # Q = <w, h> / sqrt(W): a fresh cell's spread of Q across actions ~0.5 instead of ~6
            "lf-scaled-q": dict(scaled_q=True),
            "lf-clip": dict(max_grad_norm=1.0),  # AD's per-cell clipping
            "lf-t4000": dict(target_update_every=4000),
            "dqn": dict(agent="dqn"),  # the matched MLP (LayerNorm) at the same ratio
        },
        curve_at=(50_000, 100_000, 150_000),
    ),
    "slow-anneal": Sweep(
        "slow-anneal",
        "Why the bottom cell's Q runs away under a long anneal at the AD reference's replay ratio on Asterix "
        "(asterix/lf-cpu-eps500k-ref-ratio, the cpu preset: cell 0's mean Q 32 / 78 at 100k / 200k, h_norm "
        "11 -> 127, the return at random; with epsilon at its floor by 35k, ref-ratio/lf-scaled-q held it at "
        "~3.5): is it LF's, and does the reference's clipping or a Huber loss bound it? Each run replays the "
        "first 150k steps of that run's epsilon (1.0 at 20k, falling 1.98e-6 per step: eps_end 0.703 over "
        "150k), one seed.",
        dict(
            env="asterix",
            agent="lf",
            total_steps=150_000,
            num_seeds=1,
            checkpoint_every=50_000,
            batch_size=512,
            train_every=2,
            target_update_every=1000,
            eps_end=0.703,
            eps_fraction=1.0,
        ),
        {
            "lf-huber": dict(loss="huber"),  # each sample's gradient bounded, as the MinAtar DQN's
            "lf-clip": dict(max_grad_norm=1.0),  # AD's per-cell clipping
            "dqn": dict(agent="dqn", layer_norm=True),  # backprop through the matched MLP (LayerNorm), same ratio
            "ad": dict(agent="ad"),  # the published cell (its cpu preset's widths)
            "lf": dict(),  # the control: the 1M run's first 150k under this schedule
        },
        curve_at=(50_000, 100_000, 148_800),
    ),
    "breakout": Sweep(
        "breakout",
        "The default run's game (python -m lfjax.train env=breakout: the cpu preset, 700k steps) with and "
        "without Q = <w, h>/sqrt(W), 2 seeds each.",
        dict(env="breakout", agent="lf", total_steps=700_000, num_seeds=2, checkpoint_every=350_000, **_EPS_BEFORE_S14),
        {
            "lf": dict(),
            "lf-scaled-q": dict(scaled_q=True),
        },
    ),
    "eps500k": Sweep(
        "eps500k",
        "The MinAtar cpu preset's exploration: epsilon over 500k env steps of a 1M run (eps_fraction 0.5, the "
        "schedule the paper's 5M-step curves had at 1M) against 100k (0.1, the preset before session 14). "
        "On Asterix 0.5 lifted ad from 3.48 to 4.70 at 1M (asterix/ad-cpu-eps500k); on Breakout lf is within "
        "seed noise. The preset now anneals over 0.5; breakout-lf is the minatar experiment's run "
        "(experiments/results/runs/cpu/breakout-lf, the same config), breakout-lf-eps100k the matrix's run "
        "from before the change, moved here.",
        dict(total_steps=1_000_000, num_seeds=3, checkpoint_every=250_000, eps_fraction=0.5),
        {
            "breakout-lf": dict(env="breakout", agent="lf"),
            "breakout-lf-eps100k": dict(env="breakout", agent="lf", eps_fraction=0.1, checkpoint_every=200_000),
        },
        curve_at=(100_000, 200_000, 300_000, 400_000, 500_000, 600_000, 1_000_000),
    ),
    "dqn-layernorm": Sweep(
        "dqn-layernorm",
        "Is the matched MLP DQN held back by the normalisation that LF's cpu cell has and it has not? The "
        "MinAtar cpu preset gives lf LayerNorm in every cell (FINDINGS s.2) and the matched MLP none; on Freeway "
        "the matrix's dqn trains to 28.6 against lf's 49.2 and the MinAtar DQN's ~47 "
        "(experiments/results/runs/cpu/freeway-dqn: the same config without layer_norm, seeds 0-2). Here the "
        "same MLP with LayerNorm after every hidden relu, seeds 0-1.",
        dict(agent="dqn", total_steps=1_000_000, num_seeds=2, checkpoint_every=250_000, layer_norm=True),
        {
            "freeway-dqn-layernorm": dict(env="freeway"),
            "asterix-dqn-layernorm": dict(env="asterix"),
            "seaquest-dqn-layernorm": dict(env="seaquest"),
        },
        curve_at=(100_000, 200_000, 300_000, 400_000, 500_000, 600_000, 1_000_000),
    ),
    "minatar-numpy": Sweep(
        "minatar-numpy",
        "Does lf learn the original numpy MinAtar (gymnasium:MinAtar/Breakout-v1, sticky actions in the env, "
        "stepped on the host) as it learns gymnax's Breakout? The MinAtar cpu preset, 1M steps, seeds 0-2: the "
        "comparison is the minatar experiment's gymnax run with the same config and seeds "
        "(experiments/results/runs/cpu/breakout-lf). The speed of the two envs is measured side by side in "
        "README (Gymnasium environments), not by these walls.",
        dict(agent="lf", total_steps=1_000_000, num_seeds=3, checkpoint_every=250_000),
        {"breakout-lf-numpy": dict(env="gymnasium:MinAtar/Breakout-v1")},
        curve_at=(100_000, 200_000, 300_000, 400_000, 500_000, 600_000, 1_000_000),
    ),
    "stability": Sweep(
        "stability",
        "Why LF without LayerNorm diverges (v1: every classic task, and Asterix at 630k): the forward-in-time "
        "loop's gain, the unnormalised relu h feeding Q = <tanh(W_q h), h>, or the target period? CartPole "
        "diverged fastest (v1: 66k steps), so the mechanism is studied there; h_norm_cell<l> in metrics.csv is "
        "the largest activation norm per log interval.",
        # the v1 cpu preset's values, spelled out so that later preset changes do not move the study
        dict(
            env="cartpole",
            agent="lf",
            total_steps=200_000,
            num_seeds=2,
            checkpoint_every=50_000,
            num_envs=16,
            layers=(128, 64, 64),
            lr=3e-4,
            batch_size=128,
            train_every=4,
            buffer_size=200_000,
            learning_starts=20_000,
            target_update_every=4000,
            double_q=True,
            act_on="mean",
            layer_norm=False,
            max_grad_norm=0.0,
            loss="mse",
            eps_end=0.01,
            eps_fraction=0.1,
        ),
        {
            "lf": dict(),  # the MinAtar cpu preset's LF cell as it is: no LayerNorm, no clipping, MSE
            "lf-nofwd": dict(forward_connections=False),  # no loop through time
            "lf-target500": dict(target_update_every=500),
            "lf-clip": dict(max_grad_norm=1.0),  # per-cell gradient clipping
            "lf-layernorm": dict(layer_norm=True),
        },
    ),
    "classic-preset": Sweep(
        "classic-preset",
        "The classic-control cpu preset: how many samples per env step (replay ratio) and which target period, "
        "for lf (LayerNorm, the stability fix) and dqn, on CartPole at the cpu budget (200k steps). The AD "
        "reference samples 256 transitions per env step (batch 512 every 2) with the target copied every 1000; "
        "CleanRL's CartPole DQN 12.8 (batch 128 every 10), target every 500.",
        dict(
            env="cartpole",
            total_steps=200_000,
            num_seeds=2,
            checkpoint_every=50_000,
            layers=(128, 64, 64),
            lr=2.5e-4,
            batch_size=128,
            buffer_size=50_000,
            learning_starts=10_000,
            eps_end=0.01,
            eps_fraction=0.1,
            double_q=True,
            act_on="mean",
            layer_norm=True,
        ),
        {
            # 128 samples per env step (4 envs, an update of 128 every env step), target every 1000
            "lf-ratio128-t1000": dict(agent="lf", num_envs=4, train_every=1, target_update_every=1000),
            "dqn-ratio128-t1000": dict(agent="dqn", num_envs=4, train_every=1, target_update_every=1000),
            # 32 samples per env step (the MinAtar cpu preset's ratio), target every 1000
            "lf-ratio32-t1000": dict(agent="lf", num_envs=4, train_every=4, target_update_every=1000),
            "dqn-ratio32-t1000": dict(agent="dqn", num_envs=4, train_every=4, target_update_every=1000),
            # 32 per step, target every 4000 (the MinAtar cpu preset's period)
            "lf-ratio32-t4000": dict(agent="lf", num_envs=4, train_every=4, target_update_every=4000),
            # the committed preset (32 per step, target every 1000) with Q = <w, h>/sqrt(W)
            "lf-ratio32-t1000-scaled-q": dict(
                agent="lf", num_envs=4, train_every=4, target_update_every=1000, scaled_q=True
            ),
            # the preset with rewards x 0.1 for the learner: is a LayerNorm cell's Q range
            # (|Q| <= ||h||_1 ~ 0.8 g W) what keeps LF's Q (40-64) below DQN's (81-89) at 200k?
            "lf-ratio32-t1000-reward0.1": dict(
                agent="lf", num_envs=4, train_every=4, target_update_every=1000, reward_scale=0.1
            ),
        },
    ),
    "classic-reward": Sweep(
        "classic-reward",
        "Does scaling the learner's rewards (reward_scale=0.1) lift LF on classic control, as it did on CartPole "
        "(classic-preset/lf-ratio32-t1000-reward0.1)? The committed classic cpu preset for lf, 200k steps, "
        "2 seeds: the same seeds 0 and 1 as the classic experiment's 3-seed runs of that preset "
        "(experiments/results/runs/cpu/<task>-lf), which are the comparison.",
        dict(agent="lf", preset="cpu", total_steps=200_000, num_seeds=2, checkpoint_every=50_000),
        {
            "acrobot-lf-reward0.1": dict(env="acrobot", reward_scale=0.1),
            "cartpole-lf-reward0.1": dict(env="cartpole", reward_scale=0.1),
        },
    ),
    "classic-qscale": Sweep(
        "classic-qscale",
        "Does a learned output scale per cell (q_scale=true: Q = exp(s) <w, h>) lift LF and AD on classic "
        "control? A LayerNorm cell's |Q| is bounded by ~0.8 g W (~51 g at W = 64), under CartPole's values, "
        "and reward_scale=0.1 helped CartPole but hurt Acrobot (classic-reward). The committed classic cpu "
        "preset, 200k steps, 2 seeds: the same seeds 0 and 1 as the classic experiment's 3-seed runs "
        "(experiments/results/runs/cpu/<task>-<agent>), which are the comparison.",
        dict(preset="cpu", total_steps=200_000, num_seeds=2, checkpoint_every=50_000, q_scale=True),
        {
            "cartpole-lf-qscale": dict(env="cartpole", agent="lf"),
            "acrobot-lf-qscale": dict(env="acrobot", agent="lf"),
            "cartpole-ad-qscale": dict(env="cartpole", agent="ad"),
            "acrobot-ad-qscale": dict(env="acrobot", agent="ad"),
        },
    ),
    "classic-context": Sweep(
        "classic-context",
        "Does the forward-in-time context cost LF on classic control, where the observation is the whole "
        "state? The classic cpu preset stores the acting-time context h_{t-1} in the replay (stale once the "
        "cells have moved); the AD reference re-runs the network over the 10 steps before each sampled one "
        "(context=burn_in), and the paper's ablation drops the connections (forward_connections=false). "
        "lf, 200k steps, 2 seeds: seeds 0 and 1 of the classic experiment's runs "
        "(experiments/results/runs/cpu/<task>-lf) are the comparison.",
        dict(agent="lf", preset="cpu", total_steps=200_000, num_seeds=2, checkpoint_every=50_000),
        {
            "cartpole-lf-noforward": dict(env="cartpole", forward_connections=False),
            "acrobot-lf-noforward": dict(env="acrobot", forward_connections=False),
            "cartpole-lf-burnin": dict(env="cartpole", **_BURN_IN),
            "acrobot-lf-burnin": dict(env="acrobot", **_BURN_IN),
            # burn-in from a zero context 10 steps back, against acting that carries the context
            # over episodes of 100-500 steps: is the trained-on context too short? (FINDINGS s.3)
            "acrobot-lf-burnin30": dict(env="acrobot", context="burn_in", context_len=30),
            # ad on the classic preset (burn-in) without forward connections: does what lifted lf on
            # Acrobot (-73.8 / -77.5 against -108.9 / -113.5) lift ad (-106.0 / -394.7 on the preset)?
            "acrobot-ad-noforward": dict(env="acrobot", agent="ad", forward_connections=False),
            # and without its own h_{t-1} (recurrent): no context at all, as acrobot-lf-noforward
            "acrobot-ad-nocontext": dict(env="acrobot", agent="ad", forward_connections=False, recurrent=False),
            # MountainCar (the matrix's budget, 400k), where lf never reached the flag with the context on
            "mountain_car-lf-noforward": dict(env="mountain_car", total_steps=400_000, forward_connections=False),
            # Is it the context's information or its weight at init? A cell reads 4-6 observation
            # entries beside 48-128 LayerNorm'd context units (unit variance each), so one LeCun
            # draw over the concatenation gives the observation a few % of a fresh unit's input.
            # context_init=zero: the fresh net is the context-free net, and the context rows learn.
            "acrobot-ad-ctxzero": dict(env="acrobot", agent="ad", context_init="zero"),
            # block: each input block (x, below, each context) an equal share of the variance
            "acrobot-ad-ctxblock": dict(env="acrobot", agent="ad", context_init="block"),
            "acrobot-lf-ctxzero": dict(env="acrobot", context_init="zero"),
            "mountain_car-lf-ctxzero": dict(env="mountain_car", total_steps=400_000, context_init="zero"),
        },
    ),
    "asterix-pqn-width": Sweep(
        "asterix-pqn-width",
        "Why one LF cell of the stack's parameters (width 164) reaches 30.3 on Asterix on the replay-free "
        "learner where the stack's bottom cell, as wide as 128 and reading only the observation "
        "(ablations-pqn's lf-pqn-nofwd, whose cell 0 learns from its own loss alone), evaluates at 15.7: "
        "the width, or the behaviour policy (the stack acts on the mean of its cells, the single cell on "
        "itself; PQN learns from its own rollouts)? One cell of width 128, on ablations-pqn's settings: "
        "near 30, the behaviour policy; near 16, the width.",
        _ASTERIX_PQN,
        {"single-128": dict(layers=(128,))},
        against=_ASTERIX_PQN_RUN,
    ),
    "asterix-pqn-act-on": Sweep(
        "asterix-pqn-act-on",
        "asterix-pqn-width found that the behaviour policy, not the width, holds the stack's bottom cell at ~16 "
        "on Asterix on the replay-free learner (a lone 128-wide cell: 29.3): the stack acts on the mean of its "
        "cells (act_on=mean), weak upper cells included, and every cell learns from those rollouts. Does the "
        "stack acting on its bottom cell (act_on=bottom) bring cell 0 to a lone cell's ~29, and do the upper "
        "cells, learning from cell 0's rollouts, then pass it (the per-cell eval heads)? nofwd-bottom is cell 0 "
        "without the loop through time, a lone cell in all but the upper cells reading it (its cell 0 should "
        "match single-128's 29.3; where stack-bottom's does not, the loop is what costs it); act_on=top is the "
        "other single-cell policy.",
        _ASTERIX_PQN,
        {
            "stack-bottom": dict(act_on="bottom"),
            "nofwd-bottom": dict(act_on="bottom", forward_connections=False),
            "stack-top": dict(act_on="top"),
        },
        against=_ASTERIX_PQN_RUN,
    ),
    "asterix-pqn-input-skip": Sweep(
        "asterix-pqn-input-skip",
        "LF's upper cells never pass its bottom cell on Asterix on the replay-free learner, whichever cell acts "
        "(asterix-pqn-act-on, FINDINGS s.7): an upper cell sees the observation only through the h of the cell "
        "below. AD's cells also read the observation itself (input_skip), and on the pqn experiment's runs its "
        "upper cells evaluate level with cell 0 (Asterix, 3 seeds: 22.1 / 19.1 / 22.2). Is the input skip what "
        "lets the upper cells use what the lower compute? ablations-pqn's full LF (acting on the mean of its "
        "cells) with every cell above the first also reading x_t: against asterix-lf-pqn-5seeds (9.9; final eval "
        "9.9 / 7.7 / 6.6), cell by cell.",
        _ASTERIX_PQN,
        {"skip": dict(input_skip=True)},
        against=_ASTERIX_PQN_RUN,
    ),
    "asterix-pqn-ad-parts": Sweep(
        "asterix-pqn-ad-parts",
        "The input skip alone does not keep LF's upper cells level with its bottom cell on Asterix on the "
        "replay-free learner (asterix-pqn-input-skip: final eval 10.2 / 8.8 / 7.9), where AD's are level "
        "(FINDINGS s.8). On this learner LF and AD differ in four more things: AD's cells read their own "
        "h_{t-1} (recurrent), weigh the actions with 8 heads computed from their input (attention=ad), do not "
        "scale Q by 1/sqrt(width) (scaled_q=false) and are narrower (64, 48, 48). ablations-pqn's full LF "
        "with one of AD's parts at a time, and all of the cell's at LF's widths (ad-cell), cell by cell against "
        "asterix-lf-pqn-5seeds (9.9; final eval 9.9 / 7.7 / 6.6). attention=ad costs ~5x LF's update "
        "(benchmarks/NOTES.md): its two runs take hours on the 2-core machine, the other two ~30 min.",
        _ASTERIX_PQN,
        {
            "recurrent": dict(recurrent=True),
            "unscaled": dict(scaled_q=False),
            "ad-attention": dict(attention="ad"),
            "ad-cell": dict(input_skip=True, recurrent=True, attention="ad", scaled_q=False),
        },
        against=_ASTERIX_PQN_RUN,
    ),
    "pqn-act-on": Sweep(
        "pqn-act-on",
        "Should the replay-free learner's LF act on its bottom cell? On Asterix acting on cell 0 instead of the "
        "mean of the cells trains the stack to 23.7 against 9.9 (asterix-pqn-act-on, FINDINGS s.7), but the mean "
        "was the better player on Breakout with replay and, at 3 seeds, on Seaquest pqn (55.1 against cell 0's "
        "52.6). The pqn experiment's lf-pqn runs on the five games with act_on=bottom, the same 3 seeds and "
        "settings: each row against RESULTS.md's <game>-lf-pqn (act_on=mean).",
        dict(agent="lf", learner="pqn", preset="cpu", total_steps=10_000_000, num_seeds=3, checkpoint_every=2_000_000),
        {
            f"{game}-bottom": dict(env=game, act_on="bottom")
            for game in ("breakout", "seaquest", "space_invaders", "freeway", "asterix")
        },
    ),
}


def run_dir(sweep: str, run: str) -> Path:
    return ROOT / sweep / run


def overrides(sweep: Sweep, run: str) -> dict:
    return dict(sweep.base, **sweep.runs[run], progress=False)


def run_one(sweep: Sweep, run: str, devices: int = 1) -> str:
    """Train one run unless it is done or diverged; returns its status afterwards.
    ``devices``: those visible, over which its runs are sharded (as many as fill them evenly)."""
    from experiments.run import on_devices
    from lfjax import run as lfrun
    from lfjax.config import make_config
    from lfjax.io.store import atomic_write_text

    out = run_dir(sweep.name, run)
    if (out / "summary.json").is_file():
        return "done"
    if (out / "diverged.json").is_file():
        return "diverged"
    resume = (out / "checkpoint" / "state.msgpack").is_file()
    cfg = on_devices(make_config(overrides(sweep, run), out=str(out), overwrite=True), devices)
    if resume:
        cfg, _ = lfrun.resume_config({"resume": str(out)})
    out.mkdir(parents=True, exist_ok=True)
    print(f"sweeps: {sweep.name}/{run} {'resuming' if resume else 'starting'}", flush=True)
    try:
        lfrun.run(cfg, out, resume=resume)
    except lfrun.Diverged as e:
        atomic_write_text(out / "diverged.json", json.dumps(dict(message=str(e)), indent=2))
        (out / "checkpoint" / "state.msgpack").unlink(missing_ok=True)
        return "diverged"
    (out / "checkpoint" / "state.msgpack").unlink(missing_ok=True)  # the replay is only for resuming
    return "done"


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------


def _curve(out: Path, num_seeds: int, points: tuple[int, ...]) -> list[str]:
    """Training return at each of ``points`` (env steps): the mean over seeds of the episodes
    that ended in the 5% of the run's steps before it."""
    from lfjax.io.store import read_metrics
    from lfjax.train import tail_return

    if not (out / "metrics.csv").is_file():
        return ["-"] * len(points)
    try:
        m = read_metrics(out / "metrics.csv", num_seeds)
    except (ValueError, IndexError):
        return ["-"] * len(points)
    total = json.loads((out / "config.json").read_text())["total_steps"]
    chunk = max(1, int(m["env_steps"][0, 0]))
    n_chunks = max(1, total // chunk)  # lfjax rounds total_steps down to whole log intervals
    cols = []
    for step in points:
        upto = min(int(round(min(step, total) / chunk)), n_chunks)  # a point past the rounded end: the end
        if upto > m["episodes"].shape[1] or upto < 1:
            cols.append("-")
            continue
        # the same 5% window the summary uses, ending at this point of the run
        width = max(1, int(np.ceil(0.05 * n_chunks)))
        tr = tail_return(m["episodes"][:, upto - width : upto], m["return_mean"][:, upto - width : upto], 1.0)
        cols.append(f"{np.nanmean(tr):.2f}" if np.isfinite(tr).any() else "-")
    return cols


def _points(sweep: Sweep) -> tuple[int, ...]:
    total = sweep.base["total_steps"]
    return sweep.curve_at or tuple(int(f * total) for f in (0.25, 0.5, 0.75, 1.0))


def sweep_section(sweep: Sweep) -> list[str]:
    lines = [f"## {sweep.name}", "", sweep.question, "", f"Base: `{_kv(sweep.base)}`", ""]
    at = " / ".join(f"{p // 1000:,}k" for p in _points(sweep))
    lines += [
        f"| run | overrides | train return at {at} | train per seed | eval (eps 0.05) | greedy | "
        "eval per cell (cell0 / cell1 / ...) | Q of the taken actions per cell, last row | status | wall |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run, over in sweep.runs.items():
        out = run_dir(sweep.name, run)
        n = {**sweep.base, **over}.get("num_seeds", 1)  # a run may set its own
        status, tr, ev, gr, cells, wall = "not run", "-", "-", "-", "-", "-"
        if (out / "summary.json").is_file():
            s = json.loads((out / "summary.json").read_text())
            status = "done"
            from lfjax.io.store import train_returns

            # runs started before summary.json had it: the same numbers from metrics.csv
            per_seed = s.get("train_return") or train_returns(out / "metrics.csv", n)
            tr = ", ".join(f"{x:.2f}" for x in per_seed)
            ev = f"{s['final_return_mean']:.2f}"
            gr = f"{s['greedy_return_mean']:.2f}" if "greedy_return_mean" in s else "-"
            cells = _cell_evals(s)
            wall = f"{s['wall_seconds'] / 60:.0f} min"
        elif (out / "diverged.json").is_file():
            status = json.loads((out / "diverged.json").read_text())["message"]
        elif (out / "metrics.csv").is_file():
            status = "running or interrupted"
        curve = " / ".join(_curve(out, n, _points(sweep))) if out.is_dir() else "-"
        if status == "running or interrupted":
            status = f"at {_steps_done(out):,} steps (running, or stopped there)"
        q = _last_q(out, n) if out.is_dir() else "-"
        lines.append(f"| {run} | `{_kv(over)}` | {curve} | {tr} | {ev} | {gr} | {cells} | {q} | {status} | {wall} |")
    return lines + [""] + (against_section(sweep) if sweep.against else [])


def _per_seed(summary: dict) -> dict[str, np.ndarray]:
    """A finished run's per-seed scores: ``train`` (the paper's metric) and each cell's
    final evaluation alone (``cell0``, ``cell1``, ...)."""
    heads = summary.get("eval_return_per_head", {})
    out = {"train": np.asarray(summary["train_return"], float)}
    out.update({h: np.asarray(heads[h], float) for h in heads if h.startswith("cell")})
    return out


def _ci(d) -> str:
    return f"{d.diff:+.2f} [{d.lo:.2f}, {d.hi:.2f}]"


def against_section(sweep: Sweep) -> list[str]:
    """Each finished run of ``sweep`` against its ``against`` run: the training return's and
    each cell's final evaluation's difference of means (run minus ``against``, seeds resampled
    within each run), and within each run its top cell against its cell 0 (paired by seed),
    with 95% percentile-bootstrap intervals (:func:`experiments.aggregate.difference`)."""
    ref_dir = ROOT / sweep.against
    if not (ref_dir / "summary.json").is_file():
        return [f"Against `{sweep.against}`: not finished, no comparison.", ""]
    ref = _per_seed(json.loads((ref_dir / "summary.json").read_text()))
    cells = cell_heads(ref)

    def within(scores: dict) -> str:
        own = cell_heads(scores)  # the run's own top cell: a run may have other layers than ``against``
        if len(own) < 2:
            return "-"
        return _ci(difference(scores[own[-1]] - scores["cell0"], np.zeros_like(scores["cell0"])))

    ref_cells = " / ".join(f"{ref[c].mean():.2f}" for c in cells)
    lines = [
        f"Against `{sweep.against}` (train {ref['train'].mean():.2f}; final eval per cell {ref_cells}; "
        f"its top cell vs cell0 {within(ref)}): each run minus it, and each run's top cell minus its "
        "cell0 (paired by seed); 95% percentile-bootstrap intervals over seeds.",
        "",
        "| run | train | " + " | ".join(cells) + " | top cell vs cell0, within the run |",
        "|---|---|" + "---|" * len(cells) + "---|",
    ]
    for run in sweep.runs:
        path = run_dir(sweep.name, run) / "summary.json"
        if not path.is_file():
            continue
        mine = _per_seed(json.loads(path.read_text()))
        diffs = [_ci(difference(mine[k], ref[k])) if k in mine else "-" for k in ("train", *cells)]
        lines.append(f"| {run} | " + " | ".join(diffs) + f" | {within(mine)} |")
    return lines + [""]


def _cell_evals(summary: dict) -> str:
    """Mean over seeds of each cell's final evaluation alone (eps 0.05): which cell is best,
    whichever acted; "-" for one cell (its only head is the acting one)."""
    heads = summary.get("eval_return_per_head", {})
    return " / ".join(f"{np.mean(heads[h]):.2f}" for h in cell_heads(heads)) or "-"


def _last_q(out: Path, num_seeds: int) -> str:
    """Mean over seeds of each cell's mean Q of the taken actions in the last metrics row: a
    value far above any return the run reached is an overestimate compounding."""
    from lfjax.io.store import read_metrics

    try:
        m = read_metrics(out / "metrics.csv", num_seeds)
    except (OSError, ValueError, IndexError):
        return "-"
    cells = sorted(k for k in m if k.startswith("q_mean_cell"))
    vals = [np.nanmean(m[k][:, -1]) for k in cells]
    return " / ".join(f"{v:.2f}" for v in vals) if vals and np.isfinite(vals).any() else "-"


def _steps_done(out: Path) -> int:
    with open(out / "metrics.csv") as f:
        last = f.read().strip().splitlines()[-1]
    header = open(out / "metrics.csv").readline().strip().split(",")
    return int(float(last.split(",")[header.index("env_steps")])) if not last.startswith(header[0] + ",") else 0


def _kv(d: dict) -> str:
    def fmt(v):
        return "[" + ",".join(str(x) for x in v) + "]" if isinstance(v, tuple | list) else str(v).lower()

    return " ".join(f"{k}={fmt(v)}" for k, v in d.items())


def write_report() -> Path:
    body = [
        "# Diagnostic sweeps",
        "",
        "Generated by `python -m experiments.sweeps report` from `results/<sweep>/<run>/`; do not edit by hand.",
        "Rerun one: `python -m experiments.sweeps <sweep> <run>` (the overrides below on the base, on",
        "`python -m lfjax.train`). Train return: the paper's metric (training episodes of the last 5% of steps",
        "before each point, mean over seeds).",
        "",
    ]
    for sweep in SWEEPS.values():
        if (ROOT / sweep.name).is_dir():
            body += sweep_section(sweep)
    MD.write_text("\n".join(body))
    print(f"sweeps: wrote {MD}", flush=True)
    return MD


def main(argv: list[str] | None = None) -> int:
    from experiments.run import split_cpu
    from lfjax.config import ConfigError, make_config, parse_duration, wants_help

    argv = sys.argv[1:] if argv is None else argv
    if wants_help(argv):
        print(f"{__doc__}\nNAME: one of {', '.join(SWEEPS)}")
        return 0
    if argv == ["report"]:
        write_report()
        return 0
    if not argv or argv[0] not in SWEEPS:
        print(f"usage: python -m experiments.sweeps {{{'|'.join(SWEEPS)}}} [RUN ...] | report", file=sys.stderr)
        return 2
    sweep = SWEEPS[argv[0]]
    options = {k: a.split("=", 1)[1] for a in argv[1:] for k in ("cpu_devices", "time_limit") if a.startswith(f"{k}=")}
    runs = [a for a in argv[1:] if "=" not in a] or list(sweep.runs)
    bad = [r for r in runs if r not in sweep.runs]
    if bad:
        print(f"error: run {bad[0]!r} not in sweep {sweep.name!r}; accepted: {', '.join(sweep.runs)}", file=sys.stderr)
        return 2
    try:
        unknown = [a for a in argv[1:] if "=" in a and a.split("=", 1)[0] not in options]
        if unknown:
            raise ConfigError(f"argument {unknown[0]!r}: accepted keys cpu_devices, time_limit (and run names)")
        limit = parse_duration("time_limit", options["time_limit"]) if "time_limit" in options else None
        devices = split_cpu(options.get("cpu_devices", "auto"), [make_config(overrides(sweep, r)) for r in runs])
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    # only now: lfjax.run imports gymnax, which starts the XLA backend (no more splitting)
    from lfjax.run import graceful_stop_signals, stop_after

    graceful_stop_signals()
    timed_out = stop_after(limit) if limit else None
    started = time.time()
    try:
        for run in runs:
            print(f"sweeps: {sweep.name}/{run}: {run_one(sweep, run, devices)}", flush=True)
    except KeyboardInterrupt:
        why = f"time_limit={options['time_limit']} reached" if timed_out and timed_out.is_set() else "interrupted"
        print(f"sweeps: {why}; rerun the same command to continue", file=sys.stderr)
        return 130
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        write_report()
    print(f"sweeps: {time.time() - started:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
