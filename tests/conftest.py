"""Test configuration: float64 available, no silent rank promotion, headless matplotlib."""

import os
import warnings

import jax
import matplotlib

matplotlib.use("Agg")
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# tests call the CLI's main() in this process: it must not write to the user's compilation
# cache (test_cache.py runs the CLI with the cache on, in subprocesses with their own HOME)
os.environ.setdefault("JGRANULAR_NO_CACHE", "1")

# Hypothesis imports libcst when it reports a failing example, and libcst's import raises a
# DeprecationWarning (mypy_extensions) that filterwarnings=error turns into an INTERNALERROR
# hiding the failure. Import it once here, with that warning silenced.
with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    try:
        import libcst  # noqa: F401
    except ImportError:
        pass
