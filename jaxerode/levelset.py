"""Level sets: surface motion by a normal speed and a velocity (equation 2), and reinitialisation.

A level set ``phi`` is a signed distance on a regular grid: negative inside the solid, positive
outside (the paper's convention), in length units. Equation (2) moves the surface with a normal
speed ``s``: ``phi_t + s |grad phi| = 0``; ``s > 0`` moves the surface outward (mass added), ``s < 0``
inward (mass removed). An external velocity ``u`` adds ``u . grad phi``.

Schemes (Osher and Fedkiw, *Level Set Methods and Dynamic Implicit Surfaces*, ch. 3, 6, 7):

* one-sided derivatives by WENO5 (Jiang and Peng 2000; fifth order where smooth) or ENO2 (second
  order, cheaper);
* Godunov's upwind Hamiltonian for ``s |grad phi|`` and upwinding by the sign of each velocity
  component for ``u . grad phi``;
* TVD Runge-Kutta 3 in time (Shu and Osher 1988), stable for ``dt sum_a (|s| + |u_a|) / h_a <= 1``
  (we default to a CFL number of 0.5).

Reinitialisation restores ``|grad phi| = 1`` by the PDE ``phi_t + S(phi0) (|grad phi| - 1) = 0``
with the Russo-Smereka (2000) sub-cell fix: cells next to the interface are driven towards the
distance ``phi0 / |grad phi0|`` computed from the initial field, so the zero level stays put to
sub-cell accuracy. It runs a fixed number of pseudo-time steps in a ``lax.scan``, so it jits and
differentiates (forward and reverse). Fast marching, the paper's choice, does neither.

All functions take one field; ``jax.vmap`` them over a stack of bodies. Spacings may be traced
arrays (each body has its own). Outside the grid the field is extrapolated linearly.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

SCHEMES = ("weno5", "eno2")

# WENO5 smoothness regulariser (units of gradient^2: a signed distance has |grad phi| = 1). A
# constant, not Fedkiw's data-dependent max, so the scheme stays smooth for differentiation.
_WENO_EPS = 1e-6


def _pad_linear(phi, axis: int, width: int):
    """Pad ``width`` ghost cells on both ends of ``axis`` by linear extrapolation."""
    n = phi.shape[axis]
    first = jax.lax.slice_in_dim(phi, 0, 1, axis=axis)
    second = jax.lax.slice_in_dim(phi, 1, 2, axis=axis)
    last = jax.lax.slice_in_dim(phi, n - 1, n, axis=axis)
    before = jax.lax.slice_in_dim(phi, n - 2, n - 1, axis=axis)
    k = jnp.arange(1, width + 1, dtype=phi.dtype)
    shape = [1] * phi.ndim
    shape[axis] = width
    k = k.reshape(shape)
    lo = first - jnp.flip(k, axis) * (second - first)
    hi = last + k * (last - before)
    return jnp.concatenate([lo, phi, hi], axis=axis)


def _weno5_terms(v1, v2, v3, v4, v5):
    """The Jiang-Peng WENO5 combination of five consecutive first differences, and its terms per
    candidate stencil i: ``A_i, B_i`` (its smoothness indicator is ``s_i = 13/12 A_i^2 + 1/4
    B_i^2``), ``s_i``, the weight ``a_i = c_i / (eps + s_i)^2``, the value ``p_i``, and ``sum a``."""
    A1, B1 = v1 - 2 * v2 + v3, v1 - 4 * v2 + 3 * v3
    A2, B2 = v2 - 2 * v3 + v4, v2 - v4
    A3, B3 = v3 - 2 * v4 + v5, 3 * v3 - 4 * v4 + v5
    s1 = 13.0 / 12.0 * A1**2 + 0.25 * B1**2
    s2 = 13.0 / 12.0 * A2**2 + 0.25 * B2**2
    s3 = 13.0 / 12.0 * A3**2 + 0.25 * B3**2
    a1 = 0.1 / (_WENO_EPS + s1) ** 2
    a2 = 0.6 / (_WENO_EPS + s2) ** 2
    a3 = 0.3 / (_WENO_EPS + s3) ** 2
    p1 = v1 / 3.0 - 7.0 / 6.0 * v2 + 11.0 / 6.0 * v3
    p2 = -v2 / 6.0 + 5.0 / 6.0 * v3 + v4 / 3.0
    p3 = v3 / 3.0 + 5.0 / 6.0 * v4 - v5 / 6.0
    total = a1 + a2 + a3
    weno = (a1 * p1 + a2 * p2 + a3 * p3) / total
    return weno, (A1, A2, A3), (B1, B2, B3), (s1, s2, s3), (a1, a2, a3), (p1, p2, p3), total


def _weno5(v1, v2, v3, v4, v5):
    """Jiang-Peng WENO5 combination of five consecutive first differences."""
    return _weno5_terms(v1, v2, v3, v4, v5)[0]


def _weno5_partials(v1, v2, v3, v4, v5):
    """``_weno5`` and its five partial derivatives, in closed form:
    ``sum_i q_i (dp_i - 2 (p_i - weno) ds_i / (eps + s_i))`` with ``q_i = a_i / sum a``."""
    weno, (A1, A2, A3), (B1, B2, B3), (s1, s2, s3), (a1, a2, a3), (p1, p2, p3), total = _weno5_terms(
        v1, v2, v3, v4, v5
    )
    q1, q2, q3 = a1 / total, a2 / total, a3 / total
    # d s_i = e_i d A_i + f_i d B_i; d weno = sum_i q_i d p_i + r_i d s_i
    e1, e2, e3 = 13.0 / 6.0 * A1, 13.0 / 6.0 * A2, 13.0 / 6.0 * A3
    f1, f2, f3 = 0.5 * B1, 0.5 * B2, 0.5 * B3
    r1 = -2.0 * q1 * (p1 - weno) / (_WENO_EPS + s1)
    r2 = -2.0 * q2 * (p2 - weno) / (_WENO_EPS + s2)
    r3 = -2.0 * q3 * (p3 - weno) / (_WENO_EPS + s3)
    g1 = q1 / 3.0 + r1 * (e1 + f1)
    g2 = -7.0 / 6.0 * q1 + r1 * (-2 * e1 - 4 * f1) - q2 / 6.0 + r2 * (e2 + f2)
    g3 = 11.0 / 6.0 * q1 + r1 * (e1 + 3 * f1) + 5.0 / 6.0 * q2 - 2 * r2 * e2 + q3 / 3.0 + r3 * (e3 + 3 * f3)
    g4 = q2 / 3.0 + r2 * (e2 - f2) + 5.0 / 6.0 * q3 + r3 * (-2 * e3 - 4 * f3)
    g5 = -q3 / 6.0 + r3 * (e3 + f3)
    return weno, (g1, g2, g3, g4, g5)


def _weno_slices(d, axis: int, n: int):
    """The six windows ``d[k : k + n]`` along ``axis``, k = 0..5."""
    return [jax.lax.slice_in_dim(d, k, k + n, axis=axis) for k in range(6)]


# (D^-, D^+) from the differences d: D^-_i = weno(d[i..i+4]), D^+_i = weno(d[i+5..i+1]).
_MINUS, _PLUS = (0, 1, 2, 3, 4), (5, 4, 3, 2, 1)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def _weno_pair(d, axis: int, n: int):
    """``(D^-, D^+)`` of the ``n`` interior cells from the first differences ``d`` (``n + 5``
    along ``axis``)."""
    v = _weno_slices(d, axis, n)
    return _weno5(*[v[k] for k in _MINUS]), _weno5(*[v[k] for k in _PLUS])


@_weno_pair.defjvp
def _weno_pair_jvp(axis, n, primals, tangents):
    # The exact derivative as five partials per side times the differences' tangents, the
    # partials computed once from the primal: reverse mode keeps those ten arrays and transposes
    # ten products, where autodiff kept and transposed every intermediate of both combinations,
    # and forward mode shares the partials between tangents.
    (d,), (dd,) = primals, tangents
    v, dv = _weno_slices(d, axis, n), _weno_slices(dd, axis, n)
    out, tan = [], []
    for ks in (_MINUS, _PLUS):
        value, partials = _weno5_partials(*[v[k] for k in ks])
        out.append(value)
        tan.append(functools.reduce(jnp.add, [g * dv[k] for g, k in zip(partials, ks)]))
    return tuple(out), tuple(tan)


def _minabs(a, b):
    return jnp.where(jnp.abs(a) <= jnp.abs(b), a, b)


HALO = {"weno5": 3, "eno2": 2}


def _one_sided_padded(p, axis: int, h, scheme: str):
    """``(D^-, D^+)`` along ``axis`` of an array padded by ``HALO[scheme]`` cells along that axis."""
    n = p.shape[axis] - 2 * HALO[scheme]
    d = jnp.diff(p, axis=axis) / h
    if scheme == "weno5":
        # cell i of the interior is p[i + 3]: D^-_i = d[i + 2], D^+_i = d[i + 3]
        return _weno_pair(d, axis, n)
    # eno2: D^-_i = d[i + 1], D^+_i = d[i + 2]; second differences at cell i are dd[i + 1]
    dd = jnp.diff(d, axis=axis) / h
    dm = jax.lax.slice_in_dim(d, 1, 1 + n, axis=axis)
    dp = jax.lax.slice_in_dim(d, 2, 2 + n, axis=axis)
    c_left = jax.lax.slice_in_dim(dd, 0, n, axis=axis)
    c_mid = jax.lax.slice_in_dim(dd, 1, 1 + n, axis=axis)
    c_right = jax.lax.slice_in_dim(dd, 2, 2 + n, axis=axis)
    return dm + 0.5 * h * _minabs(c_left, c_mid), dp - 0.5 * h * _minabs(c_mid, c_right)


def one_sided(phi, axis: int, h, scheme: str = "weno5"):
    """Backward and forward derivatives ``(D^- phi, D^+ phi)`` along ``axis`` (units phi/length).

    ``h`` is the spacing along ``axis`` (length). WENO5 is fifth order where ``phi`` is smooth;
    ENO2 second order. Beyond the grid the field is extrapolated linearly.
    """
    if scheme not in SCHEMES:
        raise ValueError(f"level-set scheme must be one of {SCHEMES}, got {scheme!r}")
    return _one_sided_padded(_pad_linear(phi, axis, HALO[scheme]), axis, h, scheme)


def _safe_sqrt(x):
    return jnp.sqrt(jnp.maximum(x, 1e-30))


def godunov_norm(derivs, sign):
    """Godunov's upwind ``|grad phi|`` for a front moving with a speed of the given sign.

    ``derivs`` is a sequence of ``(D^-, D^+)`` per axis; ``sign > 0`` (outward motion) takes
    ``max(max(D^-, 0)^2, min(D^+, 0)^2)`` per axis, ``sign < 0`` the mirror.
    """
    pos = 0.0
    neg = 0.0
    for dm, dp in derivs:
        pos = pos + jnp.maximum(jnp.maximum(dm, 0.0) ** 2, jnp.minimum(dp, 0.0) ** 2)
        neg = neg + jnp.maximum(jnp.minimum(dm, 0.0) ** 2, jnp.maximum(dp, 0.0) ** 2)
    return jnp.where(sign > 0, _safe_sqrt(pos), _safe_sqrt(neg))


def motion_rate(phi, spacing, speed=None, velocity=None, scheme: str = "weno5"):
    """Right-hand side of equation (2): ``-(s |grad phi| + u . grad phi)`` (units phi/time).

    Args:
        phi: level set (length).
        spacing: ``(d,)`` grid spacing per axis (length); may be traced.
        speed: normal speed ``s`` (length/time), a scalar or a field like ``phi``; positive moves
            the surface outward.
        velocity: ``(d, *phi.shape)`` velocity (length/time) at the cells, or None.
        scheme: ``"weno5"`` or ``"eno2"``.
    """
    spacing = jnp.asarray(spacing, phi.dtype)
    derivs = [one_sided(phi, a, spacing[a], scheme) for a in range(phi.ndim)]
    return _rate(derivs, phi, speed, velocity)


def _rate(derivs, phi, speed, velocity):
    rate = jnp.zeros_like(phi)
    if speed is not None:
        speed = jnp.asarray(speed, phi.dtype)
        rate = rate - speed * godunov_norm(derivs, speed)
    if velocity is not None:
        for a, (dm, dp) in enumerate(derivs):
            ua = velocity[a]
            rate = rate - ua * jnp.where(ua > 0, dm, dp)
    return rate


def rk3(rate_fn, phi, dt, *args):
    """One TVD Runge-Kutta 3 step (Shu-Osher) of ``phi_t = rate_fn(phi, *args)``; third order in time.

    Written in increment form (``phi + dt (k1 + k2 + 4 k3) / 6``, the same scheme), so that where the
    rate is zero ``phi`` is returned bit for bit: a region that does not move does not drift.
    ``rate_fn`` may close over traced arrays or take them in ``args``; derivatives reach both.
    """
    # Every value the rate closes over becomes an explicit input of the derivative rule, so that
    # no tracer leaks into it. (jax.closure_convert hoists only float tracers: a closed-over
    # boolean mask leaked under jax.jacfwd.)
    closed = jax.make_jaxpr(rate_fn)(phi, *args)
    n_args = len(args)

    def fn(p, *rest):
        return jax.core.eval_jaxpr(closed.jaxpr, rest[n_args:], p, *rest[:n_args])[0]

    return _rk3(fn, phi, dt, *args, *closed.consts)


def _stages_unrolled(fn, phi, dt, *consts):
    k1 = fn(phi, *consts)
    k2 = fn(phi + dt * k1, *consts)
    k3 = fn(phi + 0.25 * dt * (k1 + k2), *consts)
    return phi + dt / 6.0 * (k1 + k2 + 4.0 * k3)


def _stages_scanned(fn, phi, dt, *consts):
    # The arithmetic of _stages_unrolled, with the rate written once in a scan over the stages'
    # coefficients.
    arrival = jnp.asarray([1.0, 0.25, 0.0], phi.dtype)  # stage input: phi + (dt a) * sum of k
    weight = jnp.asarray([1.0, 1.0, 4.0], phi.dtype)

    def stage(carry, coef):
        q, total, acc = carry
        a, w = coef
        k = fn(q, *consts)
        total = total + k
        acc = acc + w * k
        return (phi + (dt * a) * total, total, acc), None

    zero = jnp.zeros_like(phi)
    # Reverse mode keeps only each stage's inputs and recomputes the rate's intermediates inside
    # the transposed stage: stacked over the three stages, those intermediates were written and
    # copied once a stage in the backward pass (at 128x64 the flume's gradient became a quarter to
    # a third faster; docs/architecture.md, "Runge-Kutta stages"). prevent_cse=False: the
    # recomputation runs in the transposed scan's body, apart from the forward loop, so there is
    # nothing for XLA to merge it with, and the barrier would only block fusion.
    stage = jax.checkpoint(stage, prevent_cse=False)
    (_, _, acc), _ = jax.lax.scan(stage, (phi, zero, zero), (arrival, weight))
    return phi + dt / 6.0 * acc


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _rk3(fn, phi, dt, *consts):
    # Undifferentiated, the stages are unrolled: XLA fuses across them (benchmarks/levelset.py:
    # a 160x80x160 step took 43 to 44 ms so, 71 to 83 ms as a scan, alternated).
    return _stages_unrolled(fn, phi, dt, *consts)


def _rk3_jvp(fn, primals, tangents):
    # Differentiated, the stages are a scan, so the rate's derivative (WENO5 per axis and side)
    # is compiled once instead of three times (docs/architecture.md, "Runge-Kutta stages"); reverse
    # mode transposes this rule. This checkpoint keeps only the step's inputs for the backward
    # pass (and _stages_scanned checkpoints each stage inside the scan). Inputs whose tangent is a
    # symbolic zero (spacings, masks) stay constants, as autodiff would keep them.
    flat_p, tree = jax.tree.flatten(primals)
    flat_t = jax.tree.leaves(tangents, is_leaf=_is_symbolic_zero)
    live = [not _is_symbolic_zero(t) for t in flat_t]

    def stages(*xs):
        it = iter(xs)
        full = jax.tree.unflatten(tree, [next(it) if keep else p for p, keep in zip(flat_p, live)])
        return _stages_scanned(fn, *full)

    return jax.jvp(
        jax.checkpoint(stages),
        [p for p, keep in zip(flat_p, live) if keep],
        [t for t, keep in zip(flat_t, live) if keep],
    )


def _is_symbolic_zero(t) -> bool:
    return isinstance(t, jax.custom_derivatives.SymbolicZero)


_rk3.defjvp(_rk3_jvp, symbolic_zeros=True)


def cfl_rate(spacing, speed=None, velocity=None, dtype=None):
    """``max over cells of sum_a (|s| + |u_a|) / h_a`` (1/time): ``dt`` times this is the CFL number."""
    spacing = jnp.asarray(spacing, dtype)
    total = 0.0
    for a in range(spacing.shape[0]):
        part = 0.0
        if speed is not None:
            part = part + jnp.abs(speed)
        if velocity is not None:
            part = part + jnp.abs(velocity[a])
        total = total + jnp.asarray(part, dtype) / spacing[a]
    return jnp.max(total)


def substep_count(rate, dt, cfl: float, max_substeps: int):
    """Substeps that keep ``dt / n * rate <= cfl``, clipped to ``[1, max_substeps]`` (traced int)."""
    n = jnp.ceil(jax.lax.stop_gradient(rate * dt) / cfl)
    return jnp.clip(n, 1, max_substeps).astype(jnp.int32)


def advance(
    phi,
    dt,
    spacing,
    speed=None,
    velocity=None,
    scheme: str = "weno5",
    cfl: float = 0.5,
    max_substeps: int = 8,
):
    """Move ``phi`` over ``dt`` (time) by equation (2) with TVD-RK3 substeps under the CFL bound.

    The substep count is chosen inside from the speeds (at most ``max_substeps``; the steps past
    the count are skipped by ``lax.cond``), so one compiled function serves every speed, and the
    scan keeps forward and reverse derivatives. Speeds and velocity are held over ``dt``.

    Returns ``(phi, cfl_number)``: the new field and ``dt / n * rate``, which exceeds ``cfl`` only
    when ``max_substeps`` was too few (the caller decides whether that is an error).
    """
    rate = cfl_rate(spacing, speed, velocity, phi.dtype)
    n = substep_count(rate, dt, cfl, max_substeps)
    sub = dt / n.astype(phi.dtype)

    def rhs(p):
        return motion_rate(p, spacing, speed, velocity, scheme)

    def body(p, i):
        p = jax.lax.cond(i < n, lambda q: rk3(rhs, q, sub), lambda q: q, p)
        return p, None

    phi, _ = jax.lax.scan(body, phi, jnp.arange(max_substeps, dtype=jnp.int32))
    return phi, sub * rate


def _neighbour_sign_change(phi0):
    """Cells whose sign differs from a neighbour's along any axis (the interface cells)."""
    near = jnp.zeros(phi0.shape, bool)
    for a in range(phi0.ndim):
        n = phi0.shape[a]
        p = _pad_linear(phi0, a, 1)
        left = jax.lax.slice_in_dim(p, 0, n, axis=a)
        right = jax.lax.slice_in_dim(p, 2, n + 2, axis=a)
        near = near | (left * phi0 <= 0) | (right * phi0 <= 0)
    return near


def _interface_distance(phi0, spacing):
    """Russo-Smereka's sub-cell distance ``phi0 / |grad phi0|`` at cells next to the interface.

    ``|grad phi0|`` is the larger of the central-difference norm and each one-sided difference
    (both estimate it; the max keeps the distance within a cell where the central difference
    cancels at a kink).
    """
    central = 0.0
    one = jnp.zeros_like(phi0)
    for a in range(phi0.ndim):
        n = phi0.shape[a]
        p = _pad_linear(phi0, a, 1)
        left = jax.lax.slice_in_dim(p, 0, n, axis=a)
        right = jax.lax.slice_in_dim(p, 2, n + 2, axis=a)
        h = spacing[a]
        central = central + ((right - left) / (2 * h)) ** 2
        one = jnp.maximum(one, jnp.maximum(jnp.abs(right - phi0), jnp.abs(phi0 - left)) / h)
    grad = jnp.maximum(_safe_sqrt(central), one)
    return phi0 / jnp.maximum(grad, 1e-12)


def reinitialise(phi0, spacing, iterations: int = 20, scheme: str = "weno5", dtau: float = 0.5):
    """Restore a signed distance (``|grad phi| = 1``) keeping the zero level of ``phi0`` in place.

    Solves ``phi_t + S(phi0) (|grad phi| - 1) = 0`` in pseudo-time with TVD-RK3, Godunov's
    Hamiltonian and WENO5 (or ENO2) derivatives, and the Russo-Smereka sub-cell fix at the cells
    next to the interface: there the update is ``-(S(phi0) |phi| - D) / h`` with ``D`` the distance
    to the interface from ``phi0`` (second order; the interface moves by a small fraction of a cell).

    Args:
        phi0: the field to redistance (length).
        spacing: ``(d,)`` spacing per axis (length).
        iterations: pseudo-time steps (static); the distance is corrected out to about
            ``iterations * dtau`` cells from the surface.
        scheme: ``"weno5"`` or ``"eno2"``.
        dtau: pseudo-time step in cells (CFL number; at most about 0.5 for RK3 with the fix).

    Returns the redistanced field (length).
    """
    spacing = jnp.asarray(spacing, phi0.dtype)
    h = jnp.min(spacing)
    tau = dtau * h
    sign = jnp.sign(phi0)
    near = _neighbour_sign_change(phi0)
    dist = _interface_distance(phi0, spacing)

    def rhs(p):
        derivs = [one_sided(p, a, spacing[a], scheme) for a in range(p.ndim)]
        far = -sign * (godunov_norm(derivs, sign) - 1.0)
        fix = -(sign * jnp.abs(p) - dist) / h
        return jnp.where(near, fix, far)

    def body(p, _):
        return rk3(rhs, p, tau), None

    phi, _ = jax.lax.scan(body, phi0, None, length=iterations)
    return phi


def gradient_norm(phi, spacing):
    """``|grad phi|`` by central differences (one-sided at the grid's edges); dimensionless for a distance."""
    spacing = jnp.asarray(spacing, phi.dtype)
    total = 0.0
    for a in range(phi.ndim):
        total = total + jnp.gradient(phi, axis=a) ** 2 / spacing[a] ** 2
    return jnp.sqrt(total)
