"""Test-wide settings: float64 (the validation tolerances and the finite-difference gradient
checks need it), strict dtype promotion, and JAX's persistent compilation cache, since
compilation dominates the time of small tests."""

import os

# Before equinox is imported (the tests' subprocesses inherit it): the gradient programs are
# kept in the on-disk cache (jaxerode._cache.cacheable_gradients says why).
os.environ.setdefault("EQX_ON_ERROR", "nan")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
# The folder outlives the checkout (a CI machine keeps the user's cache folder between runs of
# fresh checkouts), so that a second run loads its programs instead of compiling them again.
_home_cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
_cache = os.environ.get("JAXERODE_JAX_CACHE", os.path.join(_home_cache, "jaxerode", "xla-tests"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
# Commands the tests start in a subprocess use the same folder, not the user's cache.
os.environ.setdefault("JAXERODE_CACHE", os.path.abspath(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
