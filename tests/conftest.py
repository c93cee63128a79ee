import os
import tempfile

# Tests are sized for 2 CPU cores; keep XLA from oversubscribing them.
# XLA's LLVM backend at -O0: most of the suite's time is compiling tiny programs
# that then run for a second, and -O0 compiles them in about 60% of the time
# (2026-12-15, clean clone, 2 cores: 222 passed in 850 s at the default level,
# 547 s at -O0). The HLO passes (fusion, layouts) are the same; only machine code
# differs, so float results differ in the last bits from a user's run, and every
# comparison here is between programs compiled alike. What depends on the default
# level's float order is tested at it: the device-grouping tests (test_sweeps) run
# their subprocesses without these flags. LFJAX_TEST_XLA_DEFAULT=1 runs the whole
# suite at the default level (as users compile); it passes there too.
_OPT = "" if os.environ.get("LFJAX_TEST_XLA_DEFAULT") else " --xla_backend_optimization_level=0"
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true" + _OPT)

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

# One CPU device in every test process, as the tests' expectations assume: start
# the backend here, so that experiments' cpu_devices=auto (which splits the CPU only
# where nothing has run on it yet) keeps it in the tests that call their main() in
# process. The tests of the split itself run it in subprocesses.
import jax  # noqa: E402

jax.devices()
