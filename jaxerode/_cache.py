"""The on-disk cache of compiled programs (JAX's persistent compilation cache), shared by the
``jaxerode`` command and the Python API.

Compiling a rollout or its gradient takes seconds to minutes; kept on disk, a program compiles once
per scene, grid and JAX version. The folder is ``$JAXERODE_CACHE``, else
``$XDG_CACHE_HOME/jaxerode/xla``, else ``~/.cache/jaxerode/xla``, and it holds at most
``$JAXERODE_CACHE_MAX_MB`` MiB (default ``CACHE_MAX_MB``); past that JAX deletes the programs used
least recently. Nothing here imports JAX until :func:`use_compile_cache` runs.
"""

from __future__ import annotations

import math
import numbers
import os

# The size limit (MiB) where JAXERODE_CACHE_MAX_MB sets none: without one the folder grows with
# every scene, grid and JAX version a user ever ran.
CACHE_MAX_MB = 2048


def cache_dir(environ=None) -> str | None:
    """The absolute folder of the on-disk compilation cache for ``environ`` (default
    ``os.environ``), or None when ``JAXERODE_CACHE`` is ``off`` or empty.

    ``JAXERODE_CACHE`` may start with ``~`` and may be relative (to the working directory now); a
    relative ``XDG_CACHE_HOME`` is ignored, as the XDG specification asks. Surrounding spaces are
    dropped. ``~`` is the user's home, whatever ``environ`` holds."""
    env = os.environ if environ is None else environ
    path = env.get("JAXERODE_CACHE")
    if path is not None:
        path = path.strip()
        return None if path.lower() in ("", "off") else os.path.abspath(os.path.expanduser(path))
    base = os.path.expanduser(env.get("XDG_CACHE_HOME", "").strip())
    if not os.path.isabs(base):
        base = os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxerode", "xla")


def _megabytes_to_bytes(mb: float) -> int:
    """Bytes of a limit in MiB; ``math.inf`` is no limit (-1, JAX's value for it). Raises ValueError
    (without a name: the callers add it) for anything but a positive number."""
    number = isinstance(mb, numbers.Real) and not isinstance(mb, bool)
    if not (number and mb > 0):  # NaN fails too
        raise ValueError(f"must be a positive number of MiB or math.inf, got {mb!r}")
    return -1 if mb == math.inf else max(1, int(mb * 2**20))


def cache_max_bytes(environ=None) -> int:
    """The size limit (bytes) of the on-disk compilation cache for ``environ`` (default
    ``os.environ``): ``JAXERODE_CACHE_MAX_MB`` MiB, a positive number, or ``none`` for no limit (-1,
    JAX's value for it); ``CACHE_MAX_MB`` when unset. A bad value raises ValueError naming the
    variable and the value."""
    env = os.environ if environ is None else environ
    text = env.get("JAXERODE_CACHE_MAX_MB", "").strip()
    if not text:
        return CACHE_MAX_MB * 2**20
    if text.lower() == "none":
        return -1
    try:
        mb = float(text)
    except ValueError:
        mb = math.nan
    if not 0 < mb < math.inf:  # NaN fails too; no limit is spelled 'none'
        raise ValueError(f"JAXERODE_CACHE_MAX_MB must be a positive number of MiB or 'none', got {text!r}")
    return _megabytes_to_bytes(mb)


def use_compile_cache(path: str | os.PathLike | None = None, max_mb: float | None = None) -> str | None:
    """Keep this process's compiled programs on disk, as the ``jaxerode`` command does, and return
    the folder in use (None: no cache).

    Args:
        path: the folder; default: the command's (``cache_dir``), unless JAX already has one
            (``JAX_COMPILATION_CACHE_DIR``, or ``jax_compilation_cache_dir`` set by the program),
            which is then kept, an empty one (no cache) included. A path given here replaces it;
            an empty one is an error.
        max_mb: the folder's size limit in MiB (``math.inf``: none), applied whichever folder is
            used; default ``$JAXERODE_CACHE_MAX_MB``, else ``CACHE_MAX_MB``, unless JAX has a
            folder or a limit of its own already (``JAX_COMPILATION_CACHE_MAX_SIZE``, or
            ``jax_compilation_cache_max_size``), which is then kept.

    Call it before the first compilation: JAX opens its cache when it first compiles. An unwritable
    folder costs only the cache (JAX warns when it first writes). Raises ValueError naming the
    argument (or ``JAXERODE_CACHE_MAX_MB``) and the bad value, before any change.
    """
    import jax

    limit = None
    if max_mb is not None:
        try:
            limit = _megabytes_to_bytes(max_mb)
        except ValueError as e:
            raise ValueError(f"use_compile_cache: max_mb {e}") from None
    if path is not None:
        path = os.fspath(path)
        if not path.strip():
            raise ValueError(f"use_compile_cache: path must name a folder, got {path!r}")
        path = os.path.abspath(os.path.expanduser(path))
    if path is None and jax.config.jax_compilation_cache_dir is not None:
        if limit is not None:
            jax.config.update("jax_compilation_cache_max_size", limit)
        return jax.config.jax_compilation_cache_dir or None
    if path is None:
        path = cache_dir()
        if path is None:
            return None
    if limit is None:
        from_env = cache_max_bytes()  # checked even where JAX's own limit wins
        # -1, JAX's default, is taken for unset.
        jax_has_limit = jax.config.jax_compilation_cache_max_size != -1
        if not jax_has_limit and "JAX_COMPILATION_CACHE_MAX_SIZE" not in os.environ:
            limit = from_env
    if limit is not None:
        jax.config.update("jax_compilation_cache_max_size", limit)
    jax.config.update("jax_compilation_cache_dir", path)
    return path


def cacheable_gradients() -> bool:
    """Let JAX's on-disk cache keep the programs that differentiate through the linear solves.

    lineax checks every tangent and adjoint solve of ``jax.jvp`` and ``jax.grad`` with
    ``equinox.error_if``. Equinox's default (``EQX_ON_ERROR=raise``) makes that check a host
    callback, and JAX never writes a program with a host callback to its on-disk cache, so every
    gradient compiles anew in every process. ``EQX_ON_ERROR=nan`` makes a failed check return NaN
    instead of raising an error from inside the compiled program, with no callback: the
    derivative through a tangent solve that failed is NaN.

    Sets ``nan`` for this process and the processes it starts, unless ``EQX_ON_ERROR`` is set
    already (the user's choice wins). The ``jaxerode`` command calls it; a program using the
    Python API may, before it traces any gradient (equinox keeps a check it traced once, with the
    setting of that time). Returns whether it changed the setting. Equinox reads the variable
    when it is imported; after that, this sets the value its checks read (``equinox._errors``),
    so ``tests/test_fluid.py`` checks, in a fresh process, that the gradient program then has no
    callback.
    """
    if "EQX_ON_ERROR" in os.environ:
        return False
    os.environ["EQX_ON_ERROR"] = "nan"
    import sys

    errors = sys.modules.get("equinox._errors")
    if errors is not None and getattr(errors, "EQX_ON_ERROR", None) == "raise":
        errors.EQX_ON_ERROR = "nan"
    return True
