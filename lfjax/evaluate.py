"""``python -m lfjax.evaluate out=DIR [episodes=N] [epsilon=0.05] [seed=K]``.

Evaluates a saved run under its own protocol: mean return per seed and per
head (the acting policy, each cell alone, the mean of cells 0..i).
"""

from __future__ import annotations

import json
import sys

from lfjax.config import ConfigError


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        kv = dict(a.split("=", 1) for a in argv if "=" in a)
        bad = [a for a in argv if "=" not in a] + [k for k in kv if k not in ("out", "episodes", "epsilon", "seed")]
        if bad:
            raise ConfigError(f"unknown argument {bad[0]!r}; accepted: out=DIR episodes=N epsilon=X seed=K")
        if "out" not in kv:
            raise ConfigError("out=DIR is required (a run directory written by python -m lfjax.train)")
        import dataclasses

        import jax
        import numpy as np

        from lfjax.policy import load_params
        from lfjax.train import make_trainer

        cfg, _, params = load_params(kv["out"])
        try:
            episodes = int(kv.get("episodes", cfg.eval_episodes))
            epsilon = float(kv.get("epsilon", cfg.eval_epsilon))
            seed = int(kv.get("seed", 12345))
        except ValueError as e:
            raise ConfigError(f"bad value: {e}") from None
        if episodes < 1 or not 0 <= epsilon <= 1:
            raise ConfigError("episodes must be >= 1 and epsilon in [0, 1]")
        cfg = dataclasses.replace(cfg, eval_episodes=episodes, eval_epsilon=epsilon)
        trainer = make_trainer(cfg)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    keys = jax.random.split(jax.random.key(seed), cfg.num_seeds)
    ev = jax.jit(jax.vmap(trainer.evaluate))(params, keys)
    ret = np.asarray(ev.returns).mean(-1)  # [seeds, heads]
    result = {name: [float(x) for x in ret[:, p]] for p, name in enumerate(trainer.head_names)}
    for name, vals in result.items():
        print(f"{name:>10}: " + " ".join(f"{v:8.2f}" for v in vals) + f"   mean {np.mean(vals):.2f}")
    print(json.dumps({"episodes": episodes, "epsilon": epsilon, "return_per_head": result}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
