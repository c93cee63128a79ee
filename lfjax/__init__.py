"""lfjax: backprop-free deep Q-learning with Local-Forward cells, in JAX.

The layout (README, "Layout") follows the import order: :mod:`lfjax.kernels`
-> :mod:`lfjax.agents` -> :mod:`lfjax.learners` -> :mod:`lfjax.io` ->
:mod:`lfjax.drivers` -> the commands at this level (``python -m lfjax.train``,
``lfjax.evaluate``, ``lfjax.classify``, ``lfjax.merge``); the configuration and
the environments at this level are what every layer above the kernels may import.
"""
