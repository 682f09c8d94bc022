"""Density fields of solid bodies (paper 4.2: a body's mass and inertia come from its density).

Each function gives a density (mass per length^3, or mass per length^2 in 2D) at the cell centres
of a body's grid, in the body's local coordinates, as a jnp array of shape ``grid.shape`` in JAX's
default float dtype (float64 with ``jax_enable_x64``, else float32). ``constant``, ``from_function``
and ``strata`` are differentiable in their density values; ``from_file`` reads on the host.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from ._grid import Grid


def _float_dtype():
    return jnp.zeros(()).dtype


def _is_concrete(x) -> bool:
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def _check_densities(values, what: str) -> None:
    """Densities known on the host must be finite and non-negative (traced ones are not checked)."""
    if not _is_concrete(values):
        return
    v = np.asarray(values, np.float64)
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"{what} must be finite and non-negative, got {values!r}")


def constant(grid: Grid, rho) -> jnp.ndarray:
    """A uniform density ``rho`` (mass/length^3) on ``grid``."""
    _check_densities(rho, "density.constant: rho")
    r = jnp.asarray(rho, _float_dtype())
    if r.shape != ():
        raise ValueError(f"density.constant: rho must be a scalar, got shape {r.shape}")
    return jnp.full(grid.shape, r)


def from_function(grid: Grid, fn) -> jnp.ndarray:
    """The density ``fn(x)`` at the cell centres ``x`` (``grid.shape + (d,)``, local length units).

    ``fn`` maps points ``(..., d)`` to densities ``(...)`` (mass/length^3); a result that broadcasts
    to ``grid.shape`` (a scalar, say) is broadcast.
    """
    x = grid.cell_centres(_float_dtype())
    rho = jnp.asarray(fn(x))
    try:
        return jnp.broadcast_to(rho, grid.shape).astype(_float_dtype())
    except ValueError:
        raise ValueError(
            f"density.from_function: fn returned shape {rho.shape}, which does not broadcast to the "
            f"grid's {grid.shape}"
        ) from None


def strata(grid: Grid, axis: int, boundaries, densities) -> jnp.ndarray:
    """Layers of rock along ``axis``: ``densities[k]`` between ``boundaries[k - 1]`` and ``boundaries[k]``.

    ``boundaries`` are increasing local coordinates along ``axis`` (length units); the first layer
    reaches down to ``-inf`` and the last up to ``+inf``, so ``len(densities) == len(boundaries) + 1``.
    A cell belongs to the layer that holds its centre (a centre on a boundary to the upper layer).
    Differentiable in ``densities`` (mass/length^3), piecewise constant in ``boundaries``.
    """
    if not (isinstance(axis, (int, np.integer)) and 0 <= axis < grid.ndim):
        raise ValueError(f"density.strata: axis must be one of 0..{grid.ndim - 1}, got {axis!r}")
    b = np.asarray(boundaries, np.float64).reshape(-1) if _is_concrete(boundaries) else None
    if b is not None and (not np.all(np.isfinite(b)) or np.any(np.diff(b) <= 0)):
        raise ValueError(f"density.strata: boundaries must be finite and increasing, got {boundaries!r}")
    d = jnp.asarray(densities, _float_dtype())
    nb = len(b) if b is not None else jnp.shape(boundaries)[0]
    if d.shape != (nb + 1,):
        raise ValueError(
            f"density.strata: {nb} boundaries need {nb + 1} densities, got densities of shape {d.shape}"
        )
    _check_densities(densities, "density.strata: densities")
    h, o, n = grid.spacing[axis], grid.origin[axis], grid.shape[axis]
    centres = jnp.asarray(o + (np.arange(n) + 0.5) * h, _float_dtype())
    layer = jnp.searchsorted(jnp.asarray(boundaries, _float_dtype()), centres, side="right")
    line = d[layer]
    shape = [1] * grid.ndim
    shape[axis] = n
    return jnp.broadcast_to(line.reshape(shape), grid.shape)


def from_file(path, grid: Grid) -> jnp.ndarray:
    """Density (mass/length^3) read from a ``.npy`` file, or a ``.npz`` file holding one array or
    an array named ``density``, on ``grid``'s cells (array axes = grid axes, local coordinates).

    Raises ``ValueError`` naming the file when it is missing or unreadable, when its shape is not
    ``grid.shape`` (with both shapes), or when it holds negative or non-finite values.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".npy", ".npz"):
        raise ValueError(f"density.from_file: {path!r} must be a .npy or .npz file, got extension {ext!r}")
    if not os.path.isfile(path):
        raise ValueError(f"density.from_file: no such file {path!r}")
    try:
        rho = _read(path, ext)
    except Exception as e:  # numpy raises several types (ValueError among them) for a damaged file
        if str(e).startswith("density.from_file"):
            raise
        raise ValueError(f"density.from_file: cannot read {path!r}: {e}") from e
    rho = np.asarray(rho)
    if rho.shape != tuple(grid.shape):
        raise ValueError(
            f"density.from_file: {path!r} holds an array of shape {rho.shape}, expected the grid's "
            f"shape {tuple(grid.shape)}"
        )
    if not np.issubdtype(rho.dtype, np.number) or np.iscomplexobj(rho):
        raise ValueError(f"density.from_file: {path!r} holds {rho.dtype} values, expected real numbers")
    bad_finite = int(np.sum(~np.isfinite(rho)))
    bad_negative = int(np.sum(rho < 0))
    if bad_finite or bad_negative:
        raise ValueError(
            f"density.from_file: {path!r} holds {bad_finite} non-finite and {bad_negative} negative "
            "values; densities must be finite and non-negative"
        )
    return jnp.asarray(rho, _float_dtype())


def _read(path: str, ext: str) -> np.ndarray:
    if ext == ".npy":
        return np.load(path, allow_pickle=False)
    with np.load(path, allow_pickle=False) as data:
        keys = list(data.keys())
        if "density" in keys:
            return data["density"]
        if len(keys) == 1:
            return data[keys[0]]
    raise ValueError(
        f"density.from_file: {path!r} holds arrays {keys}; name the density 'density' or keep one array"
    )
