"""Errors every layer may raise, in a module that imports nothing of lfjax."""


class ConfigError(ValueError):
    """A bad setting. The message is one line, meant to be shown as is."""


class Diverged(RuntimeError):
    """A NaN or inf in a loss or parameter; the message names seeds, cells and step."""
