"""Learners: ``make_train(cfg) -> train(key)``, a run as pure jittable blocks and chunks.

- :mod:`~lfjax.learners.rollout`: what every learner shares (the carry, the env step, evaluation);
- :mod:`~lfjax.learners.trainer`: the replay learner and the harness (chunks, ``make_train``);
- :mod:`~lfjax.learners.pqn`: ``learner=pqn``, replay-free Q(lambda) on many envs.
"""
