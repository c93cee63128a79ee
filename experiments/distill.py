"""Distillation: can the local rule's cells represent a policy that plays the game?

    python -m experiments.distill teacher=DIR [seed=0] [students=lf,ad,dqn,dqn_ad,dqn_minatar,lf_skip] [states=200000]
        [updates=20000] [batch=128] [envs=16] [epsilon=0.05] [episodes=64] [out=FILE]

On Asterix the replay learner's LF stays at random by 1M steps while the
conv ``dqn_minatar`` reaches ~12 in the same harness (FINDINGS s.1). This
separates what the cell can *represent and fit* from what Q-learning makes
of it: a trained teacher (any finished run, e.g. ``asterix-dqn_minatar``)
plays ``envs`` envs at ``epsilon`` and its Q-values of every visited state
are the targets. Each student, from scratch, regresses them with its own
losses: the cpu preset's ``lf`` and ``ad`` (every cell towards the teacher's
Q of a random action, through ``Agent.fit``, no error crossing cells), the
matched MLP ``dqn``, the MLP ``dqn_ad`` with as many parameters as ``ad``, and
the conv ``dqn_minatar`` (the protocol's control: how much of the teacher a
student of its own network recovers) by backprop. Then
each plays the game. Fixed targets and no bootstrap: a student that fits and
plays well here can represent a good policy, so its replay run's failure is
the learning, not the cell.

The students read no context (``forward_connections=false recurrent=false``):
the states are i.i.d. samples of the teacher's episodes, which give no
h_{t-1} of the student's own. The states are the teacher's, so a student
that leaves them meets states it was never fit on (no DAgger).

Writes ``experiments/results/distill/<teacher run>-seed<seed>.json`` (or ``out=``)
and prints the table: per student and cell, the held-out error of the
teacher's Q (all actions), how often its greedy action is the teacher's, and
its returns at ``eval_epsilon`` (0.05) and greedy, beside the teacher's own.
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
from lfjax import envs
from lfjax.agents.accounting import lf_accounting
from lfjax.agents.dqn import matched_widths
from lfjax.config import make_config, parse_args, wants_help
from lfjax.errors import ConfigError
from lfjax.io.policy import load_params
from lfjax.io.store import CheckpointError
from lfjax.learners.rollout import act_on_head, broadcast, q_batch, reset_where
from lfjax.learners.trainer import make_trainer

OUT = Path(__file__).parent / "results" / "distill"
KEYS = {
    "teacher": str,
    "seed": int,
    "students": str,
    "states": int,
    "updates": int,
    "batch": int,
    "envs": int,
    "epsilon": float,
    "episodes": int,
    "out": str,
}
# dqn_minatar: the conv net as its own student, the control of the protocol (off the
# teacher's states and with fixed targets, how much of the teacher does a student of the
# same network recover?); dqn_ad: the MLP with as many parameters as the ad student (the cpu preset's
# AD cell has ~3.6x LF's), so that a gap between ad and dqn is not the parameter count
# lf_skip: lf whose every cell above the first also reads x_t (AD's input skip): with both
# teachers LF's bottom cell alone played best and its upper cells, which see only h of the
# cell below, worst, where AD's (which read x_t) did not (FINDINGS s.1)
STUDENTS = ("lf", "ad", "dqn", "dqn_ad", "dqn_minatar", "lf_skip")
HELD_OUT = 0.1  # of the states, never fit: where the students' errors are measured


class Visits(NamedTuple):
    obs: jax.Array  # [N, D] the teacher's visited states
    q: jax.Array  # [N, A] its Q-values there (its acting head)


def collect(trainer, params, num_envs: int, steps: int, epsilon: float, key: jax.Array) -> Visits:
    """``num_envs`` envs played ``steps`` steps by the teacher, epsilon-greedy on its
    acting head: every visited state and the head's Q-values, ``[steps * num_envs, ...]``."""
    agent, env, w = trainer.agent, trainer.env, jnp.asarray(trainer.heads[0])
    k_reset, k_run = jax.random.split(key)

    @jax.jit
    def run(k_reset, k_run):
        obs, state = envs.reset(env, k_reset, num_envs)
        ctx = broadcast(agent.init_context(), num_envs)

        def body(c, k):
            obs, state, ctx = c
            k_act, k_env = jax.random.split(k)
            a, q_head, ctx_new = act_on_head(agent, params, ctx, obs, w, epsilon, k_act)
            obs_new, state, _, term, trunc, _ = envs.step(env, k_env, state, a)
            return (obs_new, state, reset_where(term | trunc, ctx_new)), (obs, q_head)

        _, (o, q) = jax.lax.scan(body, (obs, state, ctx), jax.random.split(k_run, steps))
        return Visits(o.reshape(-1, o.shape[-1]), q.reshape(-1, q.shape[-1]))

    return run(k_reset, k_run)


def student_config(name: str, teacher_cfg, episodes: int):
    """The cpu preset's ``name`` on the teacher's env, reading no context."""
    over = dict(env=teacher_cfg.env, agent=name, preset="cpu", eval_episodes=episodes, progress=False)
    if name == "lf_skip":
        over.update(agent="lf", input_skip=True)
    if over["agent"] in ("lf", "ad"):
        over.update(forward_connections=False, recurrent=False)
    if name == "dqn_minatar":
        # the other students' optimiser and loss, so that the control differs from them in the
        # network only: on its own (RMSprop whose eps 0.01 is added to the gradient's std, Huber)
        # it fit worst of all and played at random (Asterix: held-out MSE 0.016, eval 1.05;
        # results/distill/asterix-dqn_minatar-seed0-conv-rmsprop.json, made at commit 2a8fdbe)
        over.update(optimizer="adam", lr=3e-4, loss="mse")
    if name == "dqn_ad":
        ad = student_config("ad", teacher_cfg, episodes)
        env = envs.make_env(ad.env, ad.sticky_prob, ad.max_episode_steps)
        target = lf_accounting(ad, env.obs_dim, env.num_actions).num_params
        shape = make_config(dict(over, agent="dqn")).layers  # the matched MLP's shape, scaled
        over.update(agent="dqn", dqn_layers=matched_widths(target, env.obs_dim, env.num_actions, shape))
    return make_config(over)


def describe_net(cfg) -> list[int] | str:
    """The student's widths: cells (lf, ad), MLP layers (dqn), or the conv net."""
    if cfg.agent in ("lf", "ad"):
        return list(cfg.layers)
    return "conv" if cfg.agent == "dqn_minatar" else list(cfg.dqn_layers or ()) or "matched MLP"


def distil(agent, data: Visits, updates: int, batch: int, key: jax.Array):
    """``updates`` steps of ``agent.fit`` on random (state, action) pairs of ``data``, every
    head towards the teacher's Q of that action: (params, loss per update ``[U, C]``)."""
    chex.assert_rank([data.obs, data.q], 2)
    n, num_actions = data.q.shape
    k_init, k_run = jax.random.split(key)
    params = agent.init(k_init)
    ctx = broadcast(agent.init_context(), batch)

    @jax.jit
    def run(params, opt_state, k_run):
        def body(c, k):
            params, opt_state = c
            k_i, k_a = jax.random.split(k)
            i = jax.random.randint(k_i, (batch,), 0, n)
            a = jax.random.randint(k_a, (batch,), 0, num_actions)
            y = jnp.broadcast_to(data.q[i, a][:, None], (batch, agent.num_cells))
            params, opt_state, m = agent.fit(params, opt_state, data.obs[i], ctx, a, y)
            return (params, opt_state), m.loss

        (params, _), loss = jax.lax.scan(body, (params, opt_state), jax.random.split(k_run, updates))
        return params, loss

    return run(params, agent.init_opt(params), k_run)


def fit_scores(agent, heads: np.ndarray, params, data: Visits) -> dict:
    """Per policy head (``heads [P, C]``, weights over the cells' Q) on held-out states:
    the mean squared error of the teacher's Q over all actions, and how often the
    head's greedy action is the teacher's."""
    q, _ = q_batch(agent, params, broadcast(agent.init_context(), data.obs.shape[0]), data.obs)  # [N, C, A]
    q_heads = jnp.einsum("nca,pc->npa", q, jnp.asarray(heads))
    mse = jnp.mean((q_heads - data.q[:, None, :]) ** 2, axis=(0, 2))
    agree = jnp.mean(jnp.argmax(q_heads, -1) == jnp.argmax(data.q, -1)[:, None], axis=0)
    return dict(q_mse=[float(x) for x in mse], greedy_agreement=[float(x) for x in agree])


def play(trainer, params, key: jax.Array) -> dict:
    """The harness's evaluation (every head at ``eval_epsilon``, the acting head greedy)."""
    res = jax.jit(trainer.evaluate)(params, key)
    per_head = [mean_se(np.asarray(r)) for r in res.returns]
    greedy = mean_se(np.asarray(res.greedy_returns))
    return dict(
        heads=list(trainer.head_names),
        returns=[m for m, _ in per_head],
        returns_se=[se for _, se in per_head],
        greedy=greedy[0],
        greedy_se=greedy[1],
    )


def parse(argv: list[str]) -> dict:
    opts = dict(seed=0, students=",".join(STUDENTS), states=200_000, updates=20_000, batch=128, envs=16)
    opts.update(epsilon=0.05, episodes=64, out="")
    opts.update(parse_args(argv, KEYS, "teacher=experiments/results/runs/cpu/asterix-dqn_minatar"))
    if "teacher" not in opts:
        raise ConfigError("teacher=DIR is required: a finished run's directory (config.json, checkpoint/)")
    students = [s for s in opts["students"].split(",") if s]
    bad = [s for s in students if s not in STUDENTS]
    if bad or not students:
        raise ConfigError(f"students={opts['students']!r}: choose from {','.join(STUDENTS)}")
    for k in ("states", "updates", "batch", "envs", "episodes"):
        if opts[k] < 1:
            raise ConfigError(f"{k}={opts[k]}: must be >= 1")
    if opts["states"] < 10 * opts["envs"]:
        raise ConfigError(f"states={opts['states']}: give at least 10 x envs ({10 * opts['envs']})")
    if not 0.0 <= opts["epsilon"] <= 1.0:
        raise ConfigError(f"epsilon={opts['epsilon']}: must be in [0, 1]")
    return dict(opts, students=students)


def main(argv: list[str] | None = None) -> dict:
    opts = parse(sys.argv[1:] if argv is None else argv)
    t_cfg, t_trainer, t_params = load_params(opts["teacher"])
    if not 0 <= opts["seed"] < t_cfg.num_seeds:
        raise ConfigError(f"seed={opts['seed']}: the teacher has seeds 0..{t_cfg.num_seeds - 1}")
    teacher = jax.tree.map(lambda x: x[opts["seed"]], t_params)
    key = jax.random.fold_in(jax.random.key(0), opts["seed"])
    k_data, k_eval, k_fit = jax.random.split(key, 3)
    steps = opts["states"] // opts["envs"]
    data = collect(t_trainer, teacher, opts["envs"], steps, opts["epsilon"], k_data)
    # held out by env step (the last HELD_OUT of the steps), so no held-out state sits
    # right next to a fitted one of the same episode
    cut = int(steps * (1 - HELD_OUT)) * opts["envs"]
    fit_set, test_set = (jax.tree.map(lambda x, s=s: x[s], data) for s in (slice(None, cut), slice(cut, None)))
    t_eval = make_trainer(make_config(t_cfg.to_dict(), eval_episodes=opts["episodes"]))
    result = dict(
        teacher=str(opts["teacher"]),
        teacher_agent=t_cfg.agent,
        env=t_cfg.env,
        seed=opts["seed"],
        states=int(data.obs.shape[0]),
        held_out=int(test_set.obs.shape[0]),
        epsilon=opts["epsilon"],
        updates=opts["updates"],
        batch=opts["batch"],
        teacher_q=dict(mean=float(jnp.mean(data.q)), std=float(jnp.std(data.q))),
        teacher_play=play(t_eval, teacher, k_eval),
        students={},
    )
    print(f"distill: teacher {t_cfg.agent} on {t_cfg.env}: {result['teacher_play']}", flush=True)
    for name in opts["students"]:
        cfg = student_config(name, t_cfg, opts["episodes"])
        trainer = make_trainer(cfg)
        # keyed by the student's name, not its place in students=: a student's numbers do not
        # depend on which others the command fits
        k_student = jax.random.fold_in(k_fit, STUDENTS.index(name))
        params, loss = distil(trainer.agent, fit_set, opts["updates"], opts["batch"], k_student)
        loss = np.asarray(loss)
        tail = loss[-max(1, len(loss) // 20) :].mean(0)
        result["students"][name] = dict(
            layers=describe_net(cfg),
            num_params=trainer.agent.num_params,
            train_loss_end=[float(x) for x in tail],
            **fit_scores(trainer.agent, trainer.heads, params, test_set),
            play=play(trainer, params, k_eval),
        )
        print(f"distill: {name}: {result['students'][name]}", flush=True)
    print(table(result))
    out = Path(opts["out"]) if opts["out"] else OUT / f"{Path(opts['teacher']).name}-seed{opts['seed']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return result


def table(result: dict) -> str:
    tp = result["teacher_play"]
    lines = [
        f"teacher: {result['teacher_agent']} on {result['env']} (seed {result['seed']}), "
        f"eval {tp['returns'][0]:.2f}, greedy {tp['greedy']:.2f}; teacher's Q {result['teacher_q']['mean']:.2f} "
        f"+- {result['teacher_q']['std']:.2f}; {result['states']:,} states ({result['held_out']:,} held out)",
        "",
        "| student | params | head | held-out Q error (MSE) | greedy action = teacher's | eval | greedy |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in result["students"].items():
        p = s["play"]
        for h, head in enumerate(p["heads"]):
            first = h == 0
            lines.append(
                f"| {name if first else ''} | {s['num_params'] if first else ''} | {head} | {s['q_mse'][h]:.3f} "
                f"| {s['greedy_agreement'][h]:.2f} | {p['returns'][h]:.2f} | {p['greedy']:.2f} |"
                if first
                else f"| | | {head} | {s['q_mse'][h]:.3f} | {s['greedy_agreement'][h]:.2f} | {p['returns'][h]:.2f} | |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    if wants_help(sys.argv[1:]):
        print(__doc__)
        sys.exit(0)
    try:
        main()
    except (ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
