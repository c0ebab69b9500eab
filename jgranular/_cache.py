"""JAX's persistent compilation cache for the command line.

``jgranular simulate | fit | reproduce`` compile the same programs run after run; with the
cache a second run loads them from disk instead of compiling again. The library never turns
it on by itself (importing jgranular changes no JAX setting): the CLI entry point calls
:func:`enable_compilation_cache`, and user code may call it too.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["default_cache_dir", "enable_compilation_cache"]

#: set to anything but "" or "0" to keep the CLI from using the persistent cache
NO_CACHE_ENV = "JGRANULAR_NO_CACHE"
#: overrides the cache folder
CACHE_DIR_ENV = "JGRANULAR_CACHE_DIR"


def default_cache_dir():
    """``$JGRANULAR_CACHE_DIR``, else ``$XDG_CACHE_HOME/jgranular/jax``, else
    ``~/.cache/jgranular/jax``."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jgranular" / "jax"


def enable_compilation_cache(path=None):
    """Point JAX's persistent compilation cache at ``path`` (default :func:`default_cache_dir`).

    Call it before the first compilation of the process. It does nothing, and returns None,
    when ``$JGRANULAR_NO_CACHE`` is set (to anything but "" or "0"), or when the folder cannot
    be created. A cache folder the user set already (``JAX_COMPILATION_CACHE_DIR`` or
    ``jax.config``) is kept. Every program is cached, however short its compile
    (``jax_persistent_cache_min_compile_time_secs = 0``): a CLI run is dominated by them.

    Returns:
      The cache folder in use, or None.
    """
    if os.environ.get(NO_CACHE_ENV, "") not in ("", "0"):
        return None
    import jax  # here, not at the top: the CLI imports this module before it needs jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    folder = Path(path).expanduser() if path is not None else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home must not stop a simulation
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return folder
