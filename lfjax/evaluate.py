"""``python -m lfjax.evaluate out=DIR [episodes=N] [epsilon=0.05] [seed=K] [video=true] [env=NAME]``.

Evaluates a saved run under its own protocol: mean return per seed and per
head (the acting policy, each cell alone, the mean of cells 0..i).
``env=NAME`` plays the saved policy on another env of the same observation size
and action count instead of its own: a gymnax-trained MinAtar policy on the
original game, ``env=gymnasium:MinAtar/Breakout-v1``, or the reverse.
``video=true`` also writes ``DIR/episode.gif``: one episode of seed 0's
acting policy, rendered from the observation channels.
"""

from __future__ import annotations

import dataclasses
import json
import sys

from lfjax.config import ConfigError, parse_args, wants_help
from lfjax.env_names import is_gymnasium

USAGE = "usage: python -m lfjax.evaluate out=DIR [episodes=N] [epsilon=X] [seed=K] [video=true] [env=NAME]"
ARGS = {"out": str, "episodes": int, "epsilon": float, "seed": int, "video": bool, "env": str}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if wants_help(argv):
        print(USAGE)
        return 0
    try:
        args = parse_args(argv, ARGS, "out=runs/breakout-lf-... episodes=10")
        if "out" not in args:
            raise ConfigError("out=DIR is required (a run directory written by python -m lfjax.train)")
        if args.get("episodes", 1) < 1:
            raise ConfigError(f"episodes={args['episodes']}: must be >= 1")
        if not 0.0 <= args.get("epsilon", 0.0) <= 1.0:
            raise ConfigError(f"epsilon={args['epsilon']}: must be in [0, 1]")
        import jax
        import numpy as np

        from lfjax.io.policy import load_params
        from lfjax.learners.trainer import make_trainer

        cfg, _, params = load_params(args["out"])
        if "env" in args:
            cfg = played_on(cfg, args["env"])
        if args.get("video", False) and is_gymnasium(cfg.env):
            raise ConfigError(
                f"video=true renders gymnax envs only; env={cfg.env} renders through Gymnasium's render_mode"
            )
        episodes = args.get("episodes", cfg.eval_episodes)
        epsilon = args.get("epsilon", cfg.eval_epsilon)
        seed = args.get("seed", 12345)
        # one data shard: the run's shards were devices of its own process (lfjax.drivers.sharding)
        cfg = dataclasses.replace(cfg, eval_episodes=episodes, eval_epsilon=epsilon, data_shards=1)
        trainer = make_trainer(cfg)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    keys = jax.random.split(jax.random.key(seed), jax.tree.leaves(params)[0].shape[0])
    ev = jax.jit(jax.vmap(trainer.evaluate))(params, keys)
    ret = np.asarray(ev.returns).mean(-1)  # [runs (seeds, or points x seeds), heads]
    result = {name: [float(x) for x in ret[:, p]] for p, name in enumerate(trainer.head_names)}
    for name, vals in result.items():
        print(f"{name:>10}: " + " ".join(f"{v:8.2f}" for v in vals) + f"   mean {np.mean(vals):.2f}")
    print(json.dumps({"episodes": episodes, "epsilon": epsilon, "return_per_head": result}))
    if args.get("video", False):
        path = write_gif(args["out"], trainer, jax.tree.map(lambda x: x[0], params), epsilon, seed)
        print(f"wrote {path}")
    return 0


def played_on(cfg, name: str):
    """The run's config with its policy played on env ``name``: its parameters read
    ``obs_dim`` entries and score ``num_actions`` actions, so ``name`` must have the
    same (the sticky actions and episode cap stay the run's)."""
    from lfjax.envs import make_env

    have = make_env(cfg.env, cfg.sticky_prob, cfg.max_episode_steps)
    new = make_env(name, cfg.sticky_prob, cfg.max_episode_steps)
    if (new.obs_dim, new.num_actions) != (have.obs_dim, have.num_actions):
        raise ConfigError(
            f"env={name}: {new.obs_dim} observation entries and {new.num_actions} actions; "
            f"the run's policy (env={cfg.env}) reads {have.obs_dim} and scores {have.num_actions}"
        )
    return dataclasses.replace(cfg, env=name)


PALETTE = [
    (230, 60, 60),
    (60, 160, 230),
    (250, 200, 40),
    (90, 200, 90),
    (200, 90, 220),
    (250, 140, 40),
    (40, 220, 200),
    (180, 180, 180),
    (250, 250, 250),
    (120, 80, 40),
]


def render(obs, shape, scale: int = 16):
    """An RGB frame from a flat observation: MinAtar channels get a colour each."""
    import numpy as np

    if len(shape) != 3:  # classic control: a bar per observation entry
        x = np.clip((np.asarray(obs) + 3) / 6, 0, 1)
        img = np.zeros((8, len(x) * 8, 3), np.uint8)
        for i, v in enumerate(x):
            img[8 - max(1, int(v * 8)) :, i * 8 : i * 8 + 7] = PALETTE[i % len(PALETTE)]
        return np.kron(img, np.ones((scale // 2, scale // 2, 1), np.uint8))
    grid = np.asarray(obs).reshape(shape)
    img = np.zeros(shape[:2] + (3,), np.uint8)
    for c in range(shape[2]):
        img[grid[..., c] > 0] = PALETTE[c % len(PALETTE)]
    return np.kron(img, np.ones((scale, scale, 1), np.uint8))


def write_gif(out_dir, trainer, params, epsilon, seed, max_steps: int = 2000):
    from pathlib import Path

    import jax
    from PIL import Image

    from lfjax.io.policy import Policy

    env = trainer.env
    pi = Policy(trainer, params)
    step = jax.jit(env.env.step)
    key = jax.random.key(seed)
    key, k = jax.random.split(key)
    obs, state = env.env.reset(k, env.params)
    frames = [render(obs, env.obs_shape)]
    for _ in range(max_steps):
        key, k_act, k_env = jax.random.split(key, 3)
        a = pi.act(obs, epsilon=epsilon, key=k_act)
        obs, state, _, term, trunc, info = step(k_env, state, a, env.params)
        frames.append(render(info["final_observation"], env.obs_shape))
        if bool(term) or bool(trunc):
            break
    path = Path(out_dir) / "episode.gif"
    imgs = [Image.fromarray(f) for f in frames]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=60, loop=0)
    return path


if __name__ == "__main__":
    sys.exit(main())
