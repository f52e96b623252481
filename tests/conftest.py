"""Suite-wide setup: one persistent JAX compilation cache for the session, shared by the SMAX runs the tests start
as subprocesses (they inherit the environment), so each compiles SMAX's step and reset once per suite instead of
once per run (about 10 s a run, on one thread of this 2-core machine). The compiled programs are the same either
way; the scripts themselves leave JAX's defaults alone."""
import os
import shutil
import tempfile

_CACHE = tempfile.mkdtemp(prefix="macd-tests-jax-cache-")
os.environ.update(JAX_COMPILATION_CACHE_DIR=_CACHE, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                  JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1")


def pytest_unconfigure(config):
    shutil.rmtree(_CACHE, ignore_errors=True)
