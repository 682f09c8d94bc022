"""Rigid bodies that move under forces: mass properties, gravity, buoyancy and the fluid's force,
soft contacts through signed distances, and the integrator (paper 4.2, Figure 2).

Every body slot has a kind (``Bodies.kind``):

* ``"kinematic"`` (the default): its frame moves with its given velocity and angular velocity
  (scripted, as before this module);
* ``"static"``: it never moves (ground, pillars); it pushes dynamic bodies away;
* ``"dynamic"``: its velocity and angular velocity change under gravity, buoyancy, the fluid's
  pressure and viscous force, and contacts.

The mass, centre of mass and inertia come from the level set and density grids each step
(equations 3-5, :func:`jaxerode.bodies.mass_properties`), so a body that loses material gets
lighter and turns differently. The grid moves rigidly with the frame; the level set is never
advected for the motion (paper 4.2).

**Integration.** Velocity Verlet (kick, drift, kick: second order, symplectic, exact under a
constant force), ``substeps`` times per fluid step, about the centre of mass. The angular state is the angular momentum
``L`` (world axes); the angular velocity is ``omega = R I_b^-1 R^T L`` with ``I_b`` the inertia in
the body's axes. Without a torque ``L`` stays exactly as it is, which is the gyroscopic term handled
without error: torque-free spin keeps its angular momentum and an intermediate-axis spin flips
(Dzhanibekov). The orientation is integrated as a unit quaternion (3D; an angle in 2D) and
normalised every substep, so the frame's rotation matrix stays orthonormal.

**Contacts** are soft (penalty) contacts through the signed-distance fields, the usual choice where
gradients must flow (MuJoCo's MJX does the same): ``contact_points`` points on each body's surface
(cells next to its surface, projected onto it) are tested in the other bodies' level sets, the
domain's walls and the obstacles. Each partner's contact is one spring of stiffness ``m / tau^2``
(``m`` the body's mass, the reduced mass of two dynamic bodies; ``tau`` the time constant) on the
mean depth of its points, weighted by their depth and shared out by the same weights, so that a
resting body sinks about ``g tau^2`` into its support whatever its shape; its damper (ratio
``zeta``) acts on the rate of change of the spring's force and torque, which damps a landing or
a rocking body and leaves a rolling one alone. Friction is Coulomb's: each dynamic body solves
implicitly for the velocity that sticking (below the slip speed ``eps``) would give its contact
points, and each point's friction is then cut back to ``mu f_n`` (:func:`friction_forces`).

Units: SI-like and consistent with the fluid (length, time, mass); forces mass length / time^2.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _boundary as bc
from . import bodies as solid
from ._fluid.advect import velocity_sampler
from ._frame import rotation_matrix
from ._grid import Grid
from ._grid import sample as grid_sample
from ._settings import Constant, check, setting

KINDS = solid.KIND_NAMES
# Substeps per contact time constant. A fluid step may be at most STABLE_PER_TIMECONST rigid
# substeps per tau long (velocity Verlet on a critically damped contact is stable and damps a
# landing at tau / 4); within config.substeps a step takes up to ACCURATE_PER_TIMECONST per tau,
# where friction holds a block on a slope to a hundredth of a cell and a ball rolls at 5/7 g sin
# to 1% (tests/test_rigid.py).
STABLE_PER_TIMECONST = 4
ACCURATE_PER_TIMECONST = 32
# The sticking friction's stiffness over a body's own mass, at most (see friction_forces).
STIFF_RATIO = 1e3
KINEMATIC, STATIC, DYNAMIC = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class RigidConfig:
    """Static settings of the rigid dynamics (part of :class:`~jaxerode.Config`).

    Attributes:
        substeps: the most rigid substeps per fluid step; a step takes ``ceil(32 dt / tau)``
            of them (fewer skipped), and a fluid step may be ``substeps * tau / 4`` long at most.
        contact_points: points per body tested for contact (on its surface).
        pairs: the most body pairs (each way) tested in a step, nearest first; 0: four per body
            slot. Pairs whose bounding spheres are more than two cells (and what they can travel
            in the step) apart are never tested.
        walls: the domain's non-periodic sides are walls for the bodies.
        buoyancy: Archimedes' force ``-rho_f V g`` on every dynamic body (the fluid fills the
            domain; its pressure holds no hydrostatic part, so buoyancy is added here).
        fluid_forces: the fluid's dynamic pressure and viscous stress act on the bodies too,
            explicitly (the last step's pressure and velocity). Stable only for bodies much
            heavier than the fluid they displace: explicit coupling is unstable where the
            added mass is near the body's own (a plate pushed face-on, a light body).
    """

    substeps: int = setting(8, low=1, high=10_000)
    contact_points: int = setting(256, low=4, high=65_536)
    pairs: int = setting(0, low=0, high=10**6)
    walls: bool = setting(True)
    buoyancy: bool = setting(True)
    fluid_forces: bool = setting(False)

    def __post_init__(self):
        check(self)


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """Splitting of bodies into pieces (paper 4.3), done by the outer loop between frames.

    Attributes:
        every: look for pieces every this many frames.
        min_cells: a piece with fewer inside cells is removed; its mass goes to ``into``.
        into: the field that receives a removed piece's mass (mass per fluid cell volume), or
            None: the mass is reported in the summary as removed.
    """

    every: int = setting(1, low=1, high=10**6)
    min_cells: int = setting(8, low=1, high=10**9)
    into: str | None = setting(None, kind="str")

    def __post_init__(self):
        check(self)


# The contact constants (``[rigid]``; fit-able as ``rigid.<key>``).
CONSTANTS = {
    "friction": Constant(0.5, low=0.0, unit="1", transform="log", fit_range=(1e-3, 10.0)),
    "timeconst": Constant(0.01, low=0.0, low_open=True, unit="time", transform="log", fit_range=(1e-5, 1.0)),
    "dampratio": Constant(1.0, low=0.0, unit="1", transform="log", fit_range=(1e-2, 10.0)),
    "slip_speed": Constant(
        1e-4, low=0.0, low_open=True, unit="length/time", transform="log", fit_range=(1e-8, 1.0)
    ),
}


class RigidParams(eqx.Module):
    """The contact constants (all differentiable).

    Attributes:
        friction: Coulomb's friction coefficient ``mu`` (dimensionless).
        timeconst: the contact's time constant ``tau`` (time): a resting body sinks about
            ``g tau^2`` into what holds it.
        dampratio: the contact's damping ratio ``zeta`` (1: critically damped, no bounce).
        slip_speed: ``eps``, the sliding speed below which friction is regularised (length/time).
    """

    friction: Float[Array, ""]
    timeconst: Float[Array, ""]
    dampratio: Float[Array, ""]
    slip_speed: Float[Array, ""]


def make_params(dtype=None, **values) -> RigidParams:
    """RigidParams from keyword values (the defaults of ``CONSTANTS`` where left out)."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    unknown = sorted(set(values) - set(CONSTANTS))
    if unknown:
        raise ValueError(f"rigid.make_params: unknown constant {unknown[0]!r}; known: {sorted(CONSTANTS)}")
    merged = {k: values.get(k, c.default) for k, c in CONSTANTS.items()}
    return RigidParams(**{k: jnp.asarray(v, dtype) for k, v in merged.items()})


# ---------------------------------------------------------------------------------------------
# Orientation: unit quaternions (w, x, y, z) in 3D, angles in 2D.


def quaternion_from_matrix(r):
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix (Shepperd's choice of the largest
    pivot, branch-free)."""
    t = jnp.trace(r)
    cands = jnp.stack(
        [
            jnp.stack([1 + t, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
            jnp.stack([r[2, 1] - r[1, 2], 1 + 2 * r[0, 0] - t, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
            jnp.stack([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 + 2 * r[1, 1] - t, r[1, 2] + r[2, 1]]),
            jnp.stack([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 + 2 * r[2, 2] - t]),
        ]
    )
    pivots = jnp.stack([1 + t, 1 + 2 * r[0, 0] - t, 1 + 2 * r[1, 1] - t, 1 + 2 * r[2, 2] - t])
    q = cands[jnp.argmax(pivots)]
    q = q / jnp.sqrt(jnp.sum(q * q))
    return jnp.where(q[0] < 0, -q, q)


def matrix_from_quaternion(q):
    """Rotation matrix of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def _quat_mul(a, b):
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return jnp.concatenate([jnp.stack([aw * bw - av @ bv]), aw * bv + bw * av + jnp.cross(av, bv)])


def _quat_turn(omega, h):
    """The unit quaternion of a turn by ``omega h`` (a rotation vector), smooth at zero."""
    v = omega * h
    a2 = jnp.sum(v * v)
    small = a2 < 1e-12
    a = jnp.sqrt(jnp.where(small, 1.0, a2))
    half_sin = jnp.where(small, 0.5 - a2 / 48.0, jnp.sin(0.5 * a) / a)
    half_cos = jnp.where(small, 1.0 - a2 / 8.0, jnp.cos(0.5 * a))
    return jnp.concatenate([half_cos[None], half_sin * v])


def _cross(a, b):
    """``a x b`` in 3D; in 2D the z-component (a scalar per point) as a ``(..., 1)`` array."""
    if a.shape[-1] == 2:
        return (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])[..., None]
    return jnp.cross(a, b)


def _spin(w, r):
    """``omega x r`` (2D: ``w`` is ``(..., 1)``)."""
    if r.shape[-1] == 2:
        return w * jnp.stack([-r[..., 1], r[..., 0]], -1)
    return jnp.cross(w, r)


# ---------------------------------------------------------------------------------------------
# Contact points: a fixed number of points on each body's surface, chosen inside the step.


def _priority(shape, dtype):
    """A fixed pseudo-random number in [0, 1) per cell, so that the chosen surface cells spread
    over the whole surface (a raster order would take one end of it)."""
    n = math.prod(shape)
    i = jnp.arange(n, dtype=jnp.uint32)
    # an integer hash (a few multiply-xorshift rounds): cheap, and the same on every backend
    x = i * jnp.uint32(0x9E3779B1)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x85EBCA77)
    x = x ^ (x >> 13)
    return (x >> 8).astype(dtype) / float(1 << 24)


def surface_samples(bodies: solid.Bodies, count: int):
    """``count`` points on each body's surface (world length), with each point's share of the surface
    (world area; 0 for an unused entry) and the body's surface area: ``(b, count, d)``,
    ``(b, count)``, ``(b,)``.

    The points are cells within a cell of the surface (``|phi| < h``), projected onto it along the
    level set's normal (central differences at the chosen cells only); which of those cells are
    taken is a fixed pseudo-random choice, the same every step for a shape that does not change.
    The surface area is the smoothed delta function's integral ``sum delta(phi) dV`` (``phi`` a
    distance near the surface, as reinitialisation keeps it).
    """
    d = bodies.ndim
    dtype = bodies.phi.dtype
    shape = bodies.shape
    cells = math.prod(shape)
    count = min(count, cells)
    h = jnp.min(bodies.spacing, axis=1)  # (b,) local
    pri = _priority(shape, dtype)

    def one(phi, hh, spacing, origin):
        near = jnp.abs(phi) < hh
        score = jnp.where(near.reshape(-1), pri, -1.0)
        top, idx = jax.lax.top_k(score, count)
        valid = top >= 0
        w = 1.5 * hh
        x = jnp.clip(phi / w, -1.0, 1.0)
        delta = jnp.where(jnp.abs(phi) < w, 0.5 * (1.0 + jnp.cos(math.pi * x)) / w, 0.0)
        area = jnp.sum(delta) * jnp.prod(spacing)
        ijk = jnp.unravel_index(idx, shape)
        grad = []
        for a in range(d):
            up = [c if b != a else jnp.minimum(c + 1, shape[a] - 1) for b, c in enumerate(ijk)]
            dn = [c if b != a else jnp.maximum(c - 1, 0) for b, c in enumerate(ijk)]
            span = (up[a] - dn[a]).astype(dtype) * spacing[a]
            grad.append((phi[tuple(up)] - phi[tuple(dn)]) / jnp.maximum(span, 1e-30))
        g = jnp.stack(grad, -1)
        n_local = g / jnp.sqrt(jnp.sum(g * g, -1, keepdims=True) + 1e-30)
        centre = jnp.stack([origin[a] + (ijk[a].astype(dtype) + 0.5) * spacing[a] for a in range(d)], -1)
        local = centre - phi.reshape(-1)[idx][:, None] * n_local  # onto the surface
        return local, valid, area

    local, valid, area_local = jax.vmap(one)(bodies.phi, h, bodies.spacing, bodies.origin)
    world = bodies.frame.to_world(local)
    s = bodies.frame.scale
    area = area_local * s ** (d - 1)
    n_valid = jnp.maximum(jnp.sum(valid, axis=1), 1).astype(dtype)
    share = jnp.where(valid, (area / n_valid)[:, None], 0.0)
    share = jnp.where(bodies.active[:, None], share, 0.0)
    return world, share, jnp.where(bodies.active, area, 0.0)


# ---------------------------------------------------------------------------------------------
# Forces.


class Motion(eqx.Module):
    """The rigid state about the centre of mass, in world axes (inside a step).

    Attributes:
        centre: ``(b, d)`` centre of mass (length).
        velocity: ``(b, d)`` its velocity (length/time).
        momentum: ``(b, w)`` angular momentum about it (mass length^2 / time).
        orientation: ``(b, 4)`` unit quaternions (3D) or ``(b, 1)`` angles (2D, radians).
        com_local: ``(b, d)`` the centre of mass in the body's local coordinates (local length).
        inertia_body: ``(b, w, w)`` inertia about the centre of mass in the body's axes.
        mass, volume: ``(b,)``.
    """

    centre: Float[Array, "b d"]
    velocity: Float[Array, "b d"]
    momentum: Float[Array, "b w"]
    orientation: Float[Array, "b q"]
    com_local: Float[Array, "b d"]
    inertia_body: Float[Array, "b w w"]
    mass: Float[Array, " b"]
    volume: Float[Array, " b"]

    def rotation(self):
        """``(b, d, d)`` rotation matrices."""
        if self.orientation.shape[-1] == 1:
            return jax.vmap(lambda a: rotation_matrix(a[0], 2))(self.orientation)
        return jax.vmap(matrix_from_quaternion)(self.orientation)

    def angular_velocity(self):
        """``(b, w)`` in world axes: ``R I_b^-1 R^T L`` (0 for a massless slot)."""
        if self.orientation.shape[-1] == 1:
            i = self.inertia_body[:, 0, 0]
            return jnp.where((i > 0)[:, None], self.momentum / jnp.where(i > 0, i, 1.0)[:, None], 0.0)
        r = self.rotation()
        ok = self.mass > 0
        inv = jnp.linalg.inv(jnp.where(ok[:, None, None], self.inertia_body, jnp.eye(3, dtype=r.dtype)))
        w = jnp.einsum("bij,bjk,blk,bl->bi", r, inv, r, self.momentum)
        return jnp.where(ok[:, None], w, 0.0)


def motion_of(bodies: solid.Bodies) -> Motion:
    """The bodies' rigid state about their centres of mass (equations 3-5 and 6)."""
    props = solid.mass_properties(bodies, "smooth")
    d = bodies.ndim
    r = bodies.frame.rotation
    com_local = bodies.frame.to_local(props.centre)
    v_c = bodies.velocity + _spin(bodies.angular_velocity, props.centre - bodies.frame.translation)
    if d == 2:
        inertia_body = props.inertia
        momentum = props.inertia[:, 0, :] * bodies.angular_velocity
        orientation = jnp.arctan2(r[:, 1, 0], r[:, 0, 0])[:, None]
    else:
        inertia_body = jnp.einsum("bji,bjk,bkl->bil", r, props.inertia, r)
        momentum = jnp.einsum("bij,bj->bi", props.inertia, bodies.angular_velocity)
        orientation = jax.vmap(quaternion_from_matrix)(r)
    return Motion(props.centre, v_c, momentum, orientation, com_local, inertia_body, props.mass, props.volume)


def place(bodies: solid.Bodies, motion: Motion, moving) -> solid.Bodies:
    """Write ``motion`` back into the frames and rigid velocities of the slots where ``moving``."""
    r = motion.rotation()
    s = bodies.frame.scale
    t = motion.centre - s[:, None] * jnp.einsum("bij,bj->bi", r, motion.com_local)
    w = motion.angular_velocity()
    v0 = motion.velocity + _spin(w, t - motion.centre)
    m = moving
    return eqx.tree_at(
        lambda b: (b.frame.rotation, b.frame.translation, b.velocity, b.angular_velocity),
        bodies,
        (
            jnp.where(m[:, None, None], r.astype(bodies.phi.dtype), bodies.frame.rotation),
            jnp.where(m[:, None], t, bodies.frame.translation),
            jnp.where(m[:, None], v0, bodies.velocity),
            jnp.where(m[:, None], w, bodies.angular_velocity),
        ),
    )


class Fluid(eqx.Module):
    """What the rigid stage reads of the fluid: the last step's pressure and velocity."""

    grid: Grid = eqx.field(static=True)
    boundaries: tuple = eqx.field(static=True)
    pressure: Float[Array, "..."]
    u: tuple
    density: Float[Array, ""]
    viscosity: Float[Array, ""]


def fluid_force(bodies: solid.Bodies, motion: Motion, fluid: Fluid):
    """Force ``(b, d)`` and torque ``(b, w)`` about the centre of mass of the fluid's dynamic
    pressure and viscous stress on each body's surface (buoyancy is added by :func:`advance`).

    At each body cell near the surface: the surface point ``x_s`` and normal ``n``, the pressure
    and velocity one fluid cell outside it (``x_s + l n``), the traction ``-p n + rho nu (u -
    v_body) / l``, weighted by the smoothed delta function's share of the surface."""
    d = bodies.ndim
    g, bcs = fluid.grid, fluid.boundaries
    pad = (1,) * d
    surface, n = solid.surface_points(bodies)
    ell = g.min_spacing
    probe = surface + ell * n
    pp = bc.pad_cells(fluid.pressure, g, bcs)
    p = grid_sample(g, pp, g.offsets(None), probe)
    u = velocity_sampler(g, bcs, fluid.u)(probe)
    v_body = bodies.velocity.reshape((-1,) + pad + (d,)) + _spin(
        bodies.angular_velocity.reshape((bodies.capacity,) + pad + (bodies.angular_velocity.shape[-1],)),
        surface - bodies.frame.translation.reshape((-1,) + pad + (d,)),
    )
    traction = -p[..., None] * n + fluid.density * fluid.viscosity * (u - v_body) / ell
    s = bodies.frame.scale.reshape((-1,) + pad)
    phi = bodies.phi * s
    hw = 1.5 * (jnp.min(bodies.spacing, axis=1) * bodies.frame.scale).reshape((-1,) + pad)
    x = jnp.clip(phi / hw, -1.0, 1.0)
    delta = jnp.where(jnp.abs(phi) < hw, 0.5 * (1.0 + jnp.cos(math.pi * x)) / hw, 0.0)
    cell = (jnp.prod(bodies.spacing, axis=1) * bodies.frame.scale**d).reshape((-1,) + pad)
    weight = (delta * cell)[..., None] * bodies.active.reshape((-1,) + pad + (1,))
    f = traction * weight
    axes = tuple(range(1, d + 1))
    force = jnp.sum(f, axis=axes)
    arm = surface - motion.centre.reshape((-1,) + pad + (d,))
    torque = jnp.sum(_cross(arm, f), axis=axes)
    return force, torque


def _partner_distance(phi, spacing, origin, frame, points):
    """A body's distance (world length), its outward normal and nothing else at world ``points``
    (``(k, d)``)."""

    def one(x):
        return solid._sample_one(phi, spacing, origin, frame, x, True)

    val, grad = jax.vmap(jax.value_and_grad(one))(points)
    n = grad / jnp.sqrt(jnp.sum(grad * grad, -1, keepdims=True) + 1e-30)
    return val, n


def _walls(points, grid: Grid):
    """The nearest non-periodic domain side's distance (positive inside the domain) and inward
    normal at ``points`` (``(..., d)``): ``(..., 2 d)`` distances and ``(2 d, d)`` normals."""
    d = grid.ndim
    lo = jnp.asarray(grid.origin, points.dtype)
    hi = lo + jnp.asarray(grid.size, points.dtype)
    dist, normals = [], []
    for a in range(d):
        e = jnp.zeros(d, points.dtype).at[a].set(1.0)
        far = 1e6 if grid.periodic[a] else 0.0
        dist += [points[..., a] - lo[a] + far, hi[a] - points[..., a] + far]
        normals += [e, -e]
    return jnp.stack(dist, -1), jnp.stack(normals)


class Contacts(eqx.Module):
    """The contacts of one pose: per probed body ``i`` and partner, at each of ``i``'s surface
    points, the normal (out of the partner), the normal force and the partner's velocity there.

    Partners are the world's (walls, then obstacles: ``(b, P, k)`` arrays) and the bodies of the
    tested pairs (``(M, k)`` arrays: pair ``m`` is ``i``'s points in body ``j``, see
    :class:`Pairs`)."""

    world_normal: Float[Array, "b p k d"]
    world_fn: Float[Array, "b p k"]
    world_velocity: Float[Array, "b p k d"]
    pair_normal: Float[Array, "m k d"] | None
    pair_fn: Float[Array, "m k"] | None


class Pairs(eqx.Module):
    """The body pairs tested in one fluid step: ``i``'s points in ``j``'s level set, and whether
    each of the ``M`` entries is a live pair (entries past the live ones are padding)."""

    i: Array
    j: Array
    live: Array


def choose_pairs(bodies, motion, points, share, config: RigidConfig, dt) -> Pairs | None:
    """The pairs worth testing over a step ``dt``: both active, one dynamic, and bounding spheres
    (about the centre of mass, through the farthest surface point) less than two cells plus what
    they can travel in ``dt`` apart; at most ``config.pairs`` (default ``4 b``), nearest first. A
    body's work then grows with its neighbours, not with the stack."""
    b = points.shape[0]
    if b < 2:
        return None
    dynamic = bodies.active & (bodies.kind == DYNAMIC)
    valid = share > 0
    centre = jnp.where(dynamic[:, None], motion.centre, jnp.mean(points, axis=1))
    reach = jnp.sqrt(jnp.max(jnp.where(valid, jnp.sum((points - centre[:, None]) ** 2, -1), 0.0), axis=1))
    w = _angular(motion, dynamic, bodies)
    speed = jnp.sqrt(jnp.sum(jnp.where(dynamic[:, None], motion.velocity, bodies.velocity) ** 2, -1))
    speed = speed + jnp.sqrt(jnp.sum(w * w, -1)) * reach
    gap = jnp.sqrt(jnp.sum((centre[:, None] - centre[None]) ** 2, -1)) - reach[:, None] - reach[None]
    slack = 2.0 * jnp.max(jnp.min(bodies.spacing, axis=1) * bodies.frame.scale)
    slack = slack + (speed[:, None] + speed[None]) * dt
    ok = (
        bodies.active[:, None]
        & bodies.active[None]
        & ~jnp.eye(b, dtype=bool)
        & (dynamic[:, None] | dynamic[None])
        & (gap < slack)
    )
    m = min(b * (b - 1), config.pairs if config.pairs else max(2, 4 * b))
    order = jnp.argsort(jnp.where(ok, gap, jnp.inf).reshape(-1))[:m]
    return Pairs(order // b, order % b, ok.reshape(-1)[order])


def _rigid_point_velocity(bodies, motion, dynamic, w, i, x):
    """Body ``i``'s velocity at world points ``x`` (dynamic: about its centre of mass)."""
    centre = jnp.where(dynamic[i], motion.centre[i], bodies.frame.translation[i])
    v = jnp.where(dynamic[i], motion.velocity[i], bodies.velocity[i])
    moves = bodies.active[i] & (bodies.kind[i] != STATIC)
    return jnp.where(moves, v + _spin(w[i], x - centre), 0.0)


def _angular(motion, dynamic, bodies):
    w = motion.angular_velocity()
    return jnp.where(dynamic[:, None], w, bodies.angular_velocity)


def normal_contacts(
    bodies, motion, points, share, params: RigidParams, config: RigidConfig, grid, obstacles, t, pairs=None
):
    """The contacts' springs at one pose: a :class:`Contacts` and, per body and partner, the spring
    force and its torque about the body's centre of mass: ``(b, P, d)``, ``(b, P, w)`` for the
    world's partners and ``(b, b, d)``, ``(b, b, w)`` for body ``i``'s points in body ``j``
    (None for a single slot).

    Each partner's contact is one spring on the weighted mean depth of the points in it (weights
    ``a delta``, so a point entering adds force from nothing), of stiffness ``m / tau^2`` (the
    reduced mass of a pair), shared out by weight: a resting body sinks about ``g tau^2`` whatever
    the size of its contact patch."""
    b, k, d = points.shape
    dtype = points.dtype
    dynamic = bodies.active & (bodies.kind == DYNAMIC)
    inv_m = jnp.where(dynamic, 1.0 / jnp.where(dynamic, motion.mass, 1.0), 0.0)
    tau = params.timeconst
    arms = points - motion.centre[:, None]

    def spring(depth, a, m_eff):
        depth = jnp.maximum(depth, 0.0)
        w = a * depth
        weight = w / jnp.maximum(jnp.sum(w), 1e-30)
        return weight * (m_eff * jnp.sum(weight * depth) / (tau * tau))

    def world_of(i):
        x = points[i]
        dists, normals, vels = [], [], []
        if grid is not None and config.walls:
            wd, wn = _walls(x, grid)
            dists.append(wd.T)
            normals.append(jnp.broadcast_to(wn[:, None, :], (2 * d, k, d)))
            vels.append(jnp.zeros((2 * d, k, d), dtype))
        for ob in obstacles:

            def sd(p, ob=ob):
                return ob.signed_distance(p[None], t)[0]

            val, grad = jax.vmap(jax.value_and_grad(sd))(x)
            dists.append(val[None])
            normals.append((grad / jnp.sqrt(jnp.sum(grad * grad, -1, keepdims=True) + 1e-30))[None])
            vels.append(ob.velocity_at(x, t)[None])
        if not dists:
            z = jnp.zeros((0, k), dtype)
            return jnp.zeros((0, k, d), dtype), z, jnp.zeros((0, k, d), dtype)
        dist, nrm, vel = jnp.concatenate(dists), jnp.concatenate(normals), jnp.concatenate(vels)
        fn = jax.vmap(lambda dd: spring(-dd, share[i], motion.mass[i]))(dist)
        return nrm, jnp.where(dynamic[i], fn, 0.0), vel

    wn, wfn, wv = jax.vmap(world_of)(jnp.arange(b))
    f_w = wfn[..., None] * wn  # (b, P, k, d)
    force_w = jnp.sum(f_w, axis=2)
    torque_w = jnp.sum(_cross(arms[:, None], f_w), axis=2)
    pn = pfn = force_p = torque_p = None
    if pairs is not None:

        def pair(i, j, live):
            x = points[i]
            frame_j = jax.tree.map(lambda f: f[j], bodies.frame)
            dist, nrm = _partner_distance(bodies.phi[j], bodies.spacing[j], bodies.origin[j], frame_j, x)
            m_eff = 1.0 / (inv_m[i] + inv_m[j] + 1e-30)
            # each pair is probed both ways, so each way carries half
            fn = 0.5 * spring(-dist, share[i], m_eff)
            return nrm, jnp.where(live, fn, 0.0)

        pn, pfn = jax.vmap(pair)(pairs.i, pairs.j, pairs.live)
        f_p = pfn[..., None] * pn  # (M, k, d): on i, at i's points, from j
        force_p = jnp.sum(f_p, axis=1)
        torque_p = jnp.sum(_cross(arms[pairs.i], f_p), axis=1)
        force_p = (force_p, pairs.i, pairs.j)
    contacts = Contacts(wn, wfn, wv, pn, pfn)
    return contacts, (force_w, torque_w, force_p, torque_p)


def contact_totals(parts, centres):
    """Per body the force ``(b, d)`` and torque ``(b, w)`` about its centre of mass of per-partner
    forces and torques ``(force_w, torque_w, force_p, torque_p)`` (see :func:`normal_contacts`);
    a pair's force on ``i`` acts on ``j`` reversed, with its torque moved to ``j``'s centre."""
    force_w, torque_w, force_p, torque_p = parts
    force = jnp.sum(force_w, axis=1)
    torque = jnp.sum(torque_w, axis=1)
    if force_p is not None:
        fp, pi, pj = force_p
        b = force.shape[0]
        force = force + jax.ops.segment_sum(fp, pi, b) - jax.ops.segment_sum(fp, pj, b)
        moved = torque_p + _cross(centres[pi] - centres[pj], fp)
        torque = torque + jax.ops.segment_sum(torque_p, pi, b) - jax.ops.segment_sum(moved, pj, b)
    return force, torque


def contact_damping(before, after, params: RigidParams, h):
    """The contacts' dampers: ``2 zeta tau`` times the rate of change of each partner's spring
    force and torque between two poses ``h`` (time) apart (stiffness-proportional damping, at
    ``zeta = 1`` critical for the spring ``m / tau^2``). On the whole spring, not per point: per-
    point dampers would brake a rolling ball (its points entering the contact approach, those
    leaving recede) where this one sees a steady force. It never pulls a body onto its partner
    harder than the spring pushes it away."""
    c = 2.0 * params.dampratio * params.timeconst / h

    def one(f0, t0, f1, t1):
        fd, td = c * (f1 - f0), c * (t1 - t0)
        size2 = jnp.sum(f1 * f1, -1, keepdims=True)
        touching = size2 > 0
        size = jnp.sqrt(jnp.where(touching, size2, 1.0))
        n = f1 / size
        pull = -jnp.sum(fd * n, -1, keepdims=True)
        scale = jnp.where(pull > size, size / jnp.where(pull > size, pull, 1.0), 1.0)
        scale = jnp.where(touching, scale, 0.0)
        return fd * scale, td * scale

    fw, tw = one(before[0], before[1], after[0], after[1])
    if after[2] is None:
        return fw, tw, None, None
    fp, tp = one(before[2][0], before[3], after[2][0], after[3])
    return fw, tw, (fp, after[2][1], after[2][2]), tp


def _point_jacobian(arms):
    """``J`` with ``J (v, omega) = v + omega x r`` at arms ``r`` (``(..., d)``): ``(..., d, n)``,
    ``n`` = 3 (2D) or 6 (3D)."""
    d = arms.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(d, dtype=arms.dtype), arms.shape[:-1] + (d, d))
    if d == 2:
        s = jnp.stack([-arms[..., 1], arms[..., 0]], -1)[..., None]
    else:
        x, y, z = arms[..., 0], arms[..., 1], arms[..., 2]
        zero = jnp.zeros_like(x)
        # omega x r = -[r]_x omega
        s = -jnp.stack(
            [jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)], -2
        )
    return jnp.concatenate([eye, s], -1)


def friction_forces(bodies, motion, points, share, contacts: Contacts, params: RigidParams, step, pairs=None):
    """Coulomb friction of ``contacts`` for a kick of ``step`` (time), at the velocities ``motion``
    carries *after* the kick's other forces: force ``(b, d)`` and torque ``(b, w)`` on each body.

    Each dynamic body first solves for the velocity and angular velocity that its contacts'
    sticking conductances ``c = mu f_n / eps`` give after the kick (a 3x3 or 6x6 system, implicit,
    so a stiff contact needs no small step); each point's force there, ``-c v_t``, is then cut back
    to Coulomb's cone ``|f_t| <= mu f_n``: points that can stick stick (creeping at about
    ``eps``), the others slide with the full Coulomb force. A partner body is held at its velocity
    in that solve and takes the reaction."""
    b, k, d = points.shape
    dtype = points.dtype
    nw = 1 if d == 2 else 3
    dynamic = bodies.active & (bodies.kind == DYNAMIC)
    w = _angular(motion, dynamic, bodies)
    mu, eps = params.friction, params.slip_speed
    v_pts = jax.vmap(lambda i: _rigid_point_velocity(bodies, motion, dynamic, w, i, points[i]))(jnp.arange(b))
    eye = jnp.eye(d, dtype=dtype)

    def projector(normal):
        return eye - normal[..., :, None] * normal[..., None, :]

    # the world's partners: (b, P, k)
    proj_w = projector(contacts.world_normal)
    cond_w = mu * contacts.world_fn / eps
    load = jnp.sum(cond_w, axis=(1, 2))
    has_pairs = contacts.pair_fn is not None and pairs is not None
    if has_pairs:
        # the pairs' partners: (M, k), at the probed body's points; j's velocity there
        proj_p = projector(contacts.pair_normal)
        cond_p = mu * contacts.pair_fn / eps
        v_j = jax.vmap(lambda i, j: _rigid_point_velocity(bodies, motion, dynamic, w, j, points[i]))(
            pairs.i, pairs.j
        )
        load = load + jax.ops.segment_sum(jnp.sum(cond_p, axis=1), pairs.i, b)
    # Bound the stiff part at STIFF_RATIO times a body's own inertia, so that the solve stays
    # well conditioned in float32 (the creep below the friction angle stays far under eps).
    inv_m = jnp.where(dynamic, 1.0 / jnp.where(dynamic, motion.mass, 1.0), 0.0)
    cap_scale = jnp.minimum(1.0, STIFF_RATIO / jnp.maximum(step * load * inv_m, 1e-30))
    cond_w = cond_w * cap_scale[:, None, None]
    cp = jnp.einsum("bpk,bpkij->bkij", cond_w, proj_w)
    cpv = jnp.einsum("bpk,bpkij,bpkj->bki", cond_w, proj_w, contacts.world_velocity)
    if has_pairs:
        cond_p = cond_p * cap_scale[pairs.i][:, None]
        cp = cp + jax.ops.segment_sum(cond_p[..., None, None] * proj_p, pairs.i, b)
        cpv = cpv + jax.ops.segment_sum(jnp.einsum("mk,mkij,mkj->mki", cond_p, proj_p, v_j), pairs.i, b)
    arms = points - motion.centre[:, None]
    jac = _point_jacobian(arms)  # (b, k, d, n)
    mass = jnp.where(dynamic, motion.mass, 1.0)
    if d == 2:
        inertia = motion.inertia_body  # (b, 1, 1), the same in every frame
    else:
        r = motion.rotation()
        inertia = jnp.einsum("bij,bjk,blk->bil", r, motion.inertia_body, r)
    n = d + nw
    big_m = jnp.zeros((b, n, n), dtype)
    big_m = big_m.at[:, :d, :d].set(mass[:, None, None] * eye)
    big_m = big_m.at[:, d:, d:].set(jnp.where(dynamic[:, None, None], inertia, jnp.eye(nw, dtype=dtype)))
    a_mat = big_m + step * jnp.einsum("bkin,bkij,bkjm->bnm", jac, cp, jac)
    u_pred = jnp.concatenate([motion.velocity, w], -1)
    rhs = jnp.einsum("bnm,bm->bn", big_m, u_pred) + step * jnp.einsum("bkin,bki->bn", jac, cpv)
    u_stick = jnp.linalg.solve(a_mat, rhs[..., None])[..., 0]
    # each point's force at the sticking solution, cut back to Coulomb's cone |f_t| <= mu f_n
    v_end = jnp.einsum("bkin,bn->bki", jac, u_stick)
    v_end = jnp.where(dynamic[:, None, None], v_end, v_pts)

    def cone(f, fn):
        size = jnp.sqrt(jnp.sum(f * f, -1) + 1e-30)
        return f * jnp.minimum(1.0, mu * fn / size)[..., None]

    vt_w = jnp.einsum("bpkij,bpkj->bpki", proj_w, v_end[:, None] - contacts.world_velocity)
    f_w = cone(-cond_w[..., None] * vt_w, contacts.world_fn)
    f_w = jnp.where(dynamic[:, None, None, None], f_w, 0.0)  # (b, P, k, d) on i at its points
    force = jnp.sum(f_w, axis=(1, 2))
    torque = jnp.sum(_cross(arms[:, None], f_w), axis=(1, 2))
    if has_pairs:
        vt_p = jnp.einsum("mkij,mkj->mki", proj_p, v_end[pairs.i] - v_j)
        f_p = cone(-cond_p[..., None] * vt_p, contacts.pair_fn)
        f_p = jnp.where(dynamic[pairs.i][:, None, None], f_p, 0.0)  # (M, k, d) on i, from j
        x = points[pairs.i]
        force = force + jax.ops.segment_sum(jnp.sum(f_p, 1), pairs.i, b)
        torque = torque + jax.ops.segment_sum(
            jnp.sum(_cross(x - motion.centre[pairs.i][:, None], f_p), 1), pairs.i, b
        )
        # the reaction on each partner j
        force = force - jax.ops.segment_sum(jnp.sum(f_p, 1), pairs.j, b)
        torque = torque - jax.ops.segment_sum(
            jnp.sum(_cross(x - motion.centre[pairs.j][:, None], f_p), 1), pairs.j, b
        )
    return force, torque


# ---------------------------------------------------------------------------------------------
# The rigid stage of a step.


def advance(
    bodies: solid.Bodies,
    params: RigidParams,
    config: RigidConfig,
    dt,
    gravity,
    grid: Grid | None = None,
    obstacles=(),
    t=0.0,
    fluid: Fluid | None = None,
) -> solid.Bodies:
    """Move the bodies over ``dt`` (time): kinematic ones along their velocities, dynamic ones under
    gravity (``gravity``, length/time^2), buoyancy and the fluid's force (with ``fluid``) and the
    contacts with each other, the walls of ``grid`` and ``obstacles``, in up to ``config.substeps``
    velocity-Verlet substeps. Static bodies stay where they are. Pure and differentiable."""
    d = bodies.ndim
    dtype = bodies.phi.dtype
    dynamic = bodies.active & (bodies.kind == DYNAMIC)
    kinematic = bodies.active & (bodies.kind == KINEMATIC)
    moved = solid.move_frames(bodies, dt)
    bodies = eqx.tree_at(
        lambda b: (b.frame.rotation, b.frame.translation),
        bodies,
        (
            jnp.where(kinematic[:, None, None], moved.frame.rotation, bodies.frame.rotation),
            jnp.where(kinematic[:, None], moved.frame.translation, bodies.frame.translation),
        ),
    )
    still = bodies.active & (bodies.kind == STATIC)
    bodies = eqx.tree_at(
        lambda b: (b.velocity, b.angular_velocity),
        bodies,
        (
            jnp.where(still[:, None], 0.0, bodies.velocity),
            jnp.where(still[:, None], 0.0, bodies.angular_velocity),
        ),
    )
    motion = motion_of(bodies)
    mass = jnp.where(dynamic, motion.mass, 1.0)
    gravity = jnp.asarray(gravity, dtype)
    rho_f = 0.0 if fluid is None or not config.buoyancy else fluid.density
    external = (motion.mass - rho_f * motion.volume)[:, None] * gravity
    ext_torque = jnp.zeros(motion.momentum.shape, dtype)
    if fluid is not None and config.fluid_forces:
        ff, ft = fluid_force(bodies, motion, fluid)
        external = external + ff
        ext_torque = ext_torque + ft
    # As many substeps as resolve the contacts (ACCURATE_PER_TIMECONST per tau), at most
    # config.substeps; the others are skipped (a cond), so a short fluid step costs less.
    n_max = config.substeps
    n = jnp.clip(jnp.ceil(ACCURATE_PER_TIMECONST * dt / params.timeconst), 1, n_max)
    n = jax.lax.stop_gradient(n).astype(jnp.int32)
    h = dt / n.astype(dtype)
    # The surface samples in the body's own coordinates: they move with it between substeps.
    pts_world, share, _ = surface_samples(bodies, config.contact_points)
    pts_local = bodies.frame.to_local(pts_world)

    pairs = choose_pairs(bodies, motion, pts_world, share, config, dt)

    def springs(m_state, b):
        pts = b.frame.to_world(pts_local)
        contacts, parts = normal_contacts(b, m_state, pts, share, params, config, grid, obstacles, t, pairs)
        return pts, contacts, parts

    def kick(m_state, parts, damping, step):
        """The springs, their dampers and the external forces change the velocities over ``step``."""
        fs, ts = contact_totals(parts, m_state.centre)
        fd, td = contact_totals(damping, m_state.centre)
        return push(m_state, external + fs + fd, ext_torque + ts + td, step)

    def rub(m_state, b, pts, contacts):
        """Friction over the whole substep, at the velocities the kicks gave (implicit: it can
        stop a sliding point within the substep, never throw it back)."""
        ff, tf = friction_forces(b, m_state, pts, share, contacts, params, h, pairs)
        return push(m_state, ff, tf, h)

    def push(m_state, f, tq, step):
        v = m_state.velocity + step * f / mass[:, None]
        L = m_state.momentum + step * tq
        v = jnp.where(dynamic[:, None], v, m_state.velocity)
        L = jnp.where(dynamic[:, None], L, m_state.momentum)
        return eqx.tree_at(lambda m: (m.velocity, m.momentum), m_state, (v, L))

    def substep(carry, _):
        # velocity Verlet (kick, drift, kick): second order, exact under a constant force, and
        # symplectic; then friction, at the velocity the kicks give
        m_state, b, pts, contacts, parts, damping = carry
        m_state = kick(m_state, parts, damping, 0.5 * h)
        w = m_state.angular_velocity()
        x = m_state.centre + h * m_state.velocity
        if d == 2:
            q = m_state.orientation + h * w
        else:
            # the angular velocity at the midpoint's orientation: second order (the body's
            # axes turn during the drift, and omega = R I_b^-1 R^T L with them)
            turn = jax.vmap(lambda w_, q_, s_: _quat_mul(_quat_turn(w_, s_), q_), in_axes=(0, 0, None))
            mid = eqx.tree_at(lambda m: m.orientation, m_state, turn(w, m_state.orientation, 0.5 * h))
            q = turn(mid.angular_velocity(), m_state.orientation, h)
            q = q / jnp.sqrt(jnp.sum(q * q, -1, keepdims=True))
        x = jnp.where(dynamic[:, None], x, m_state.centre)
        q = jnp.where(dynamic[:, None], q, m_state.orientation)
        m_state = eqx.tree_at(lambda m: (m.centre, m.orientation), m_state, (x, q))
        b = place(b, m_state, dynamic)
        pts, contacts, new_parts = springs(m_state, b)
        damping = contact_damping(parts, new_parts, params, h)
        m_state = rub(kick(m_state, new_parts, damping, 0.5 * h), b, pts, contacts)
        return (m_state, b, pts, contacts, new_parts, damping), None

    pts0, contacts0, parts0 = springs(motion, bodies)
    zero_damping = jax.tree.map(jnp.zeros_like, parts0)
    carry = (motion, bodies, pts0, contacts0, parts0, zero_damping)

    def maybe(carry, i):
        return jax.lax.cond(i < n, lambda c: substep(c, None)[0], lambda c: c, carry), None

    (motion, bodies, *_), _ = jax.lax.scan(maybe, carry, jnp.arange(n_max, dtype=jnp.int32))
    bodies = place(bodies, motion, dynamic)
    return bodies


def momenta(bodies: solid.Bodies):
    """Per body the linear momentum ``(b, d)`` and the angular momentum about the world origin
    ``(b, w)`` (``m x_c x v_c + L``)."""
    m = motion_of(bodies)
    p = m.mass[:, None] * m.velocity
    return p, _cross(m.centre, p) + m.momentum
