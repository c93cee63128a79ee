"""Files: what a run writes and reads back, and the data sets it reads.

- :mod:`~lfjax.io.store`: checkpoints, ``metrics.csv``, summaries, written atomically;
- :mod:`~lfjax.io.policy`: a saved run loaded as a policy that acts on observations;
- :mod:`~lfjax.io.tb`: TensorBoard event files (``tensorboard=true``);
- :mod:`~lfjax.io.data`: classification data sets from their standard files.
"""
