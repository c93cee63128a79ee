"""Drivers: Python around the jitted chunks, and the runs laid out on devices.

- :mod:`~lfjax.drivers.driver`: the one chunk driver (setup, resume, the hooks between chunks);
- :mod:`~lfjax.drivers.sharding`: the run axis sharded over devices and hosts.
"""
