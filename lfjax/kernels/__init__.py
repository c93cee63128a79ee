"""Kernels: small pure functions, unbatched, no I/O, importing nothing else of lfjax.

- :mod:`~lfjax.kernels.dense`: ``x @ w`` with a weight gradient on XLA CPU's fast matmul;
- :mod:`~lfjax.kernels.cells`: one LF or AD cell;
- :mod:`~lfjax.kernels.network`: a stack of cells, one time step, the recurrent context;
- :mod:`~lfjax.kernels.losses`: TD targets and losses;
- :mod:`~lfjax.kernels.replay`: the time-major replay ring buffer.
"""
