"""Domain-boundary conditions: walls (moving or still, no-slip or slip), inflows, open outflows, periods.

Every side of the box has one :class:`Side`. The conditions enter the numerics in two places only:

* the boundary faces of the MAC velocity (``fix_normal_velocity``): a wall or an inflow prescribes the
  normal velocity there; an open side leaves it to the pressure projection;
* one ghost layer around each field (``pad_*``), which every stencil and every interpolation reads,
  so advection, diffusion, viscosity and the pressure solve all see the same conditions.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from ._grid import Grid, pad_ghosts, take
from ._settings import check, setting

KINDS = ("wall", "open", "inflow", "periodic")
PROFILES = ("uniform", "parabolic")


@dataclasses.dataclass(frozen=True)
class Side:
    """The condition on one side of the domain box.

    Attributes:
        kind: ``"wall"`` (closed; the pressure sees a Neumann condition), ``"open"`` (an outflow at
            pressure 0: zero-gradient velocity and scalars), ``"inflow"`` (a prescribed normal velocity
            into the domain) or ``"periodic"`` (both sides of the axis).
        velocity: a wall's own velocity (length/time), tangential to the wall: a moving lid.
        slip: a wall with free slip instead of no slip.
        speed: an inflow's speed into the domain (length/time); the peak speed for ``"parabolic"``.
        profile: ``"uniform"`` or ``"parabolic"`` (zero at the edges of the side, a channel inlet).
        values: scalar values carried in by an inflow, as ``((name, value), ...)``; others enter at 0.
    """

    kind: str = setting("wall", choices=KINDS)
    velocity: tuple[float, ...] | None = None
    slip: bool = setting(False)
    speed: float = setting(0.0, low=0.0)
    profile: str = setting("uniform", choices=PROFILES)
    values: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        check(self)
        if self.velocity is not None:
            object.__setattr__(self, "velocity", tuple(float(v) for v in self.velocity))
        object.__setattr__(self, "values", tuple((str(k), float(v)) for k, v in self.values))

    def value(self, name: str) -> float:
        return dict(self.values).get(name, 0.0)


Boundaries = tuple[tuple[Side, Side], ...]


def closed_box(ndim: int) -> Boundaries:
    """Still no-slip walls on every side."""
    return tuple((Side(), Side()) for _ in range(ndim))


def periodic_box(ndim: int) -> Boundaries:
    """Periodic along every axis."""
    return tuple((Side("periodic"), Side("periodic")) for _ in range(ndim))


def check_boundaries(grid: Grid, bcs: Boundaries) -> None:
    """Raise ``ValueError`` naming the side when the conditions do not fit the grid."""
    names = "xyz"
    if len(bcs) != grid.ndim:
        raise ValueError(f"boundaries: expected {grid.ndim} axes of (lower, upper) sides, got {len(bcs)}")
    for a, pair in enumerate(bcs):
        if len(pair) != 2:
            raise ValueError(f"boundaries: axis {names[a]} needs (lower, upper) sides, got {pair!r}")
        periodic = [s.kind == "periodic" for s in pair]
        if any(periodic) and not all(periodic):
            raise ValueError(f"boundaries.{names[a]}: a periodic side needs a periodic partner")
        if all(periodic) != grid.periodic[a]:
            raise ValueError(
                f"boundaries.{names[a]}: periodic sides and Grid.periodic[{a}]={grid.periodic[a]} disagree"
            )
        for side, where in zip(pair, ("lower", "upper")):
            if side.velocity is not None:
                if len(side.velocity) != grid.ndim:
                    raise ValueError(
                        f"boundaries.{names[a]}.{where}.velocity must have {grid.ndim} entries, "
                        f"got {side.velocity!r}"
                    )
                if side.velocity[a] != 0.0:
                    raise ValueError(
                        f"boundaries.{names[a]}.{where}.velocity must be tangential to the wall: its "
                        f"{names[a]} component is {side.velocity[a]!r}, expected 0"
                    )


def is_closed(bcs: Boundaries) -> bool:
    """True when no side fixes the pressure (no open side): the Poisson problem is singular."""
    return not any(s.kind == "open" for pair in bcs for s in pair)


def wall_velocity(side: Side, ndim: int) -> tuple[float, ...]:
    """A wall's own velocity (length/time), zero unless the side moves (a lid)."""
    return side.velocity if side.velocity is not None else (0.0,) * ndim


def inflow_profile(grid: Grid, axis: int, side: Side, dtype) -> jnp.ndarray:
    """Normal velocity (length/time, positive into the domain) on the boundary faces of ``axis``."""
    shape = tuple(1 if b == axis else n for b, n in enumerate(grid.shape))
    prof = jnp.full(shape, side.speed, dtype=dtype)
    if side.profile == "parabolic":
        for b in range(grid.ndim):
            if b == axis:
                continue
            s = (jnp.arange(grid.shape[b], dtype=dtype) + 0.5) / grid.shape[b]
            bshape = [1] * grid.ndim
            bshape[b] = grid.shape[b]
            prof = prof * (4.0 * s * (1.0 - s)).reshape(bshape)
    return prof


def fix_normal_velocity(u: tuple[jnp.ndarray, ...], grid: Grid, bcs: Boundaries):
    """Set the boundary faces of a MAC velocity: walls and inflows prescribe them; open sides copy
    the nearest interior face (zero gradient) before the projection decides them."""
    out = []
    for a, ua in enumerate(u):
        if grid.periodic[a]:
            out.append(ua)
            continue
        n = ua.shape[a]
        slabs = []
        for where, (start, inner) in zip((0, 1), ((0, 1), (n - 1, n - 2))):
            side = bcs[a][where]
            if side.kind == "wall":
                slab = jnp.zeros_like(take(ua, a, start, start + 1))
            elif side.kind == "inflow":
                sign = 1.0 if where == 0 else -1.0
                slab = sign * inflow_profile(grid, a, side, ua.dtype)
            else:  # open
                slab = take(ua, a, inner, inner + 1)
            slabs.append(slab)
        out.append(jnp.concatenate([slabs[0], take(ua, a, 1, n - 1), slabs[1]], axis=a))
    return tuple(out)


_COPY = (1.0, 0.0)  # ghost = edge: (scale, constant)


def _pad(x: jnp.ndarray, grid: Grid, ghost) -> jnp.ndarray:
    """Pad every axis of ``x`` at once; ``ghost(axis, where)`` gives that end's ``(scale,
    constant)`` rule, ``ghost = scale * edge + constant``, on a non-periodic axis."""
    rules = tuple(
        (True, _COPY, _COPY) if grid.periodic[a] else (False, ghost(a, 0), ghost(a, 1))
        for a in range(grid.ndim)
    )
    return pad_ghosts(x, rules)


def pad_cells(x: jnp.ndarray, grid: Grid, bcs: Boundaries, name: str = "") -> jnp.ndarray:
    """Add a ghost layer to a cell-centred scalar field named ``name``.

    Walls and open sides: zero normal gradient (no flux through a wall). Inflows: the inflow value
    of the field at the boundary face (Dirichlet, second order). Periodic sides: wrap.
    """

    def ghost(a, where):
        side = bcs[a][where]
        return (-1.0, 2.0 * side.value(name)) if side.kind == "inflow" else _COPY

    return _pad(x, grid, ghost)


def pad_pressure(p: jnp.ndarray, grid: Grid, bcs: Boundaries) -> jnp.ndarray:
    """Ghost layer for the pressure: 0 beyond an open side (Dirichlet), a copy elsewhere (the
    boundary face weight is 0 there, so its value never matters), wrap on periodic axes."""
    return _pad(p, grid, lambda a, where: (0.0, 0.0) if bcs[a][where].kind == "open" else _COPY)


def pad_face(ua: jnp.ndarray, axis: int, grid: Grid, bcs: Boundaries):
    """Add a ghost layer to the MAC component ``ua`` (the ``axis`` component on its faces).

    Along its own axis the boundary face is already a value, and the ghost beyond it repeats it.
    Along a tangential axis: a no-slip wall mirrors about the wall velocity
    (``ghost = 2 u_wall - u``, the wall half a cell away), a slip wall or an open side copies, an
    inflow has zero tangential velocity.
    """

    def ghost(b, where):
        side = bcs[b][where]
        if b == axis:
            return _COPY
        if side.kind == "wall" and not side.slip:
            return (-1.0, 2.0 * wall_velocity(side, grid.ndim)[axis])
        if side.kind == "inflow":
            return (-1.0, 0.0)
        return _COPY

    return _pad(ua, grid, ghost)


def boundary_face_mask(grid: Grid, bcs: Boundaries, axis: int, dtype) -> jnp.ndarray:
    """1 on faces normal to ``axis`` whose velocity the projection may change, 0 on wall and inflow
    boundary faces (their normal velocity is prescribed)."""
    shape = grid.face_shape(axis)
    m = jnp.ones(shape, dtype=dtype)
    if grid.periodic[axis]:
        return m
    n = shape[axis]
    for where, idx in ((0, 0), (1, n - 1)):
        if bcs[axis][where].kind != "open":
            m = m.at[(slice(None),) * axis + (idx,)].set(0.0)
    return m
