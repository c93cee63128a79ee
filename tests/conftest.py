import os
import tempfile

# Tests are sized for 2 CPU cores; keep XLA from oversubscribing them.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")

# Most of the suite's time is XLA compiling the same tiny programs again: in
# other tests, in the CLI's subprocesses, in the other xdist worker. One
# persistent compilation cache per test session (a fresh directory, so a run
# never reads programs compiled by another jax or another checkout) lets every
# process after the first load them instead. Set through the environment so
# that subprocesses inherit it; pytest-xdist workers inherit the controller's.
if "LFJAX_TEST_CACHE" not in os.environ:
    os.environ["LFJAX_TEST_CACHE"] = tempfile.mkdtemp(prefix="lfjax-test-xla-cache-")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ["LFJAX_TEST_CACHE"])
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
