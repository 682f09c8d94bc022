"""Level sets (equation 2 and reinitialisation) against analytic motion, Zalesak's disk, the
Russo-Smereka badly scaled field, and float64 finite differences."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from jaxerode import levelset as ls


def _cells(shape, h, origin=0.0):
    axes = [origin + (jnp.arange(n, dtype=float) + 0.5) * h for n in shape]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1)


@functools.cache
def _move_sphere(scheme):
    h = 1.0 / 64

    def run(phi, speed):
        def body(p, _):
            return ls.advance(p, 0.02, jnp.full(3, h), speed=speed, scheme=scheme), None

        (p, cfl), _ = jax.lax.scan(lambda p, _: body(p[0], _), (phi, jnp.zeros(())), None, length=25)
        return p, cfl

    return jax.jit(run), h


@pytest.mark.parametrize("scheme", ["weno5", "eno2"])
@pytest.mark.parametrize("speed", [-0.1, 0.1])
def test_sphere_moves_by_normal_speed(scheme, speed):
    """A sphere at 64^3 under a constant normal speed keeps its radius within a quarter cell of
    r0 + s t (s < 0 inward, s > 0 outward)."""
    run, h = _move_sphere(scheme)
    x = _cells((64, 64, 64), h)
    r0 = 0.3
    d = jnp.linalg.norm(x - 0.5, axis=-1)
    phi, cfl = run(d - r0, jnp.asarray(speed))
    t = 25 * 0.02
    # the zero level along many rays: radius = d - phi at the cells next to the surface
    band = jnp.abs(phi) < h
    radius = (d - phi)[band]
    expected = r0 + speed * t
    assert band.sum() > 1000
    err = float(jnp.max(jnp.abs(radius - expected))) / h
    assert err < 0.25, err
    assert 0 < float(cfl) <= 0.5


def _zalesak(n):
    h = 100.0 / n
    x = _cells((n, n), h)
    disk = jnp.linalg.norm(x - jnp.array([50.0, 75.0]), axis=-1) - 15.0
    # slot: 5 wide, 25 deep from the bottom of the disk (y from 60 to 85), centred on x = 50
    slot_d = jnp.abs(x - jnp.array([50.0, 72.5])) - jnp.array([2.5, 12.5])
    slot = jnp.linalg.norm(jnp.maximum(slot_d, 0), axis=-1) + jnp.minimum(jnp.max(slot_d, -1), 0)
    phi = jnp.maximum(disk, -slot)
    phi = ls.reinitialise(phi, jnp.full(2, h), iterations=40)
    w = 2 * np.pi / 628.0
    u = jnp.stack([-w * (x[..., 1] - 50.0), w * (x[..., 0] - 50.0)])
    return phi, u, h


def _revolve(n, steps=None):
    phi0, u, h = _zalesak(n)
    speed = float(jnp.max(jnp.sum(jnp.abs(u), 0)))
    steps = steps or int(np.ceil(628.0 * speed / (0.5 * h)))
    dt = 628.0 / steps

    @jax.jit
    def run(phi):
        def body(p, _):
            return ls.rk3(lambda q: ls.motion_rate(q, jnp.full(2, h), None, u), p, dt), None

        return jax.lax.scan(body, phi, None, length=steps)[0]

    return phi0, run(phi0), h


def test_zalesak_disk_converges():
    """Zalesak's slotted disk after one revolution: area loss and L1 shape error (area of the
    symmetric difference) at 50, 100 and 200 cells; the L1 error falls with refinement."""
    errors, losses = [], []
    for n in (50, 100, 200):
        phi0, phi, h = _revolve(n)
        a0 = float(jnp.sum(phi0 < 0)) * h * h
        a1 = float(jnp.sum(phi < 0)) * h * h
        l1 = float(jnp.sum((phi0 < 0) != (phi < 0))) * h * h
        errors.append(l1)
        losses.append((a0 - a1) / a0)
    print("Zalesak L1 error", errors, "relative area loss", losses)
    assert errors[0] > errors[1] > errors[2]
    # WENO5-RK3 literature values: about 10-20 area units of L1 error at 100 cells
    assert errors[1] < 40.0 and errors[2] < 15.0
    assert abs(losses[2]) < 0.02


@functools.cache
def _reinit(scheme):
    return jax.jit(lambda q, h: ls.reinitialise(q, h, iterations=20, scheme=scheme))


@pytest.mark.parametrize("scheme", ["weno5", "eno2"])
def test_reinitialise_badly_scaled_ellipse(scheme):
    """Russo-Smereka's test: an ellipse times a smooth positive function. After reinitialisation
    |grad phi| is within 5% of 1 within three cells of the surface, and the zero level moves by
    under a tenth of a cell."""
    n, size = 100, 4.0
    h = size / n
    x = _cells((n, n), h, -2.0)
    ellipse = jnp.sqrt(x[..., 0] ** 2 / 1.6**2 + x[..., 1] ** 2 / 0.8**2) - 1.0
    phi0 = (0.1 + (x[..., 0] - 1.05) ** 2 + (x[..., 1] - 0.6) ** 2) * ellipse
    phi = _reinit(scheme)(phi0, jnp.full(2, h))
    g = ls.gradient_norm(phi, jnp.full(2, h))
    near = jnp.abs(phi) < 3 * h
    assert float(jnp.max(jnp.abs(g - 1)[near])) < 0.05
    from skimage import measure

    points = np.concatenate(measure.find_contours(np.asarray(phi0), 0.0))
    moved = map_coordinates(np.asarray(phi), points.T, order=3) / h
    assert np.abs(moved).max() < 0.1


def test_reinitialise_sphere_times_function_3d():
    """A sphere's distance times a smooth positive function, 3D: gradient near 1 near the surface."""
    n = 40
    h = 1.0 / n
    x = _cells((n, n, n), h)
    phi0 = (jnp.linalg.norm(x - 0.5, axis=-1) - 0.3) * (0.5 + 2.0 * x[..., 0] ** 2 + x[..., 1])
    phi = jax.jit(lambda q: ls.reinitialise(q, jnp.full(3, h), iterations=20))(phi0)
    near = jnp.abs(phi) < 3 * h
    g = ls.gradient_norm(phi, jnp.full(3, h))
    assert float(jnp.max(jnp.abs(g - 1)[near])) < 0.05
    # zero level: the radius implied by phi at the cells next to the surface
    d = jnp.linalg.norm(x - 0.5, axis=-1)
    band = jnp.abs(phi) < h
    assert float(jnp.max(jnp.abs((d - phi)[band] - 0.3))) / h < 0.1


def test_advance_reports_cfl_and_substeps():
    """A step long enough to need substeps takes them (same answer as explicit short steps), and a
    step past max_substeps reports a CFL number above the bound."""
    n = 32
    h = 1.0 / n
    x = _cells((n, n), h)
    phi0 = jnp.linalg.norm(x - 0.5, axis=-1) - 0.25
    sp = jnp.full(2, h)
    p1, c1 = ls.advance(phi0, 0.05, sp, speed=-0.5, max_substeps=8)
    p2 = phi0
    for _ in range(4):  # 0.05 * 0.5 * 2 / h / 0.5 = 3.2 -> 4 substeps
        p2, _ = ls.advance(p2, 0.0125, sp, speed=-0.5, max_substeps=1)
    np.testing.assert_allclose(p1, p2, atol=1e-12)
    assert float(c1) <= 0.5
    _, c3 = ls.advance(phi0, 0.05, sp, speed=-0.5, max_substeps=2)
    assert float(c3) > 0.5


def test_unknown_scheme_names_it():
    with pytest.raises(ValueError, match="weno7"):
        ls.one_sided(jnp.zeros((8, 8)), 0, 1.0, "weno7")


# ---------------------------------------------------------------------------------------------
# Gradients through 10 steps of motion and reinitialisation.


@functools.cache
def _gradient_problem():
    n = 20
    h = 1.0 / n
    x = _cells((n, n), h)
    # off-centre ellipse-like shape: no symmetry line on the grid, so no ties in the upwinding
    phi0 = jnp.sqrt(((x[..., 0] - 0.47) / 1.2) ** 2 + ((x[..., 1] - 0.53) / 0.9) ** 2) - 0.24
    u = jnp.stack([0.3 + 0.2 * x[..., 1], -0.1 + 0.1 * x[..., 0]])
    weight = jnp.sin(4.0 * x[..., 0] + 1.0) * (1.0 + x[..., 1])
    sp = jnp.full(2, h)

    def loss(speed, phi_init):
        def body(p, _):
            p, _ = ls.advance(p, 0.013, sp, speed=speed * (1.0 + x[..., 0]), velocity=u)
            return ls.reinitialise(p, sp, iterations=3), None

        p = jax.lax.scan(body, phi_init, None, length=10)[0]
        return jnp.sum(weight * p) + jnp.sum(p**2)

    args = (jnp.asarray(-0.2), phi0)
    return jax.jit(loss), jax.jit(jax.grad(loss, argnums=(0, 1))), args


def test_gradients_through_motion_and_reinit():
    """d loss / d speed and / d initial field along a direction: reverse and forward mode against
    float64 central differences (relative 1e-4) and against each other."""
    loss, grad, (s0, phi0) = _gradient_problem()
    direction = jnp.cos(7.0 * jnp.arange(phi0.size, dtype=float).reshape(phi0.shape) / phi0.size)
    g_s, g_phi = grad(s0, phi0)
    eps = 1e-6
    fd_s = (loss(s0 + eps, phi0) - loss(s0 - eps, phi0)) / (2 * eps)
    fd_phi = (loss(s0, phi0 + eps * direction) - loss(s0, phi0 - eps * direction)) / (2 * eps)
    rev_phi = jnp.sum(g_phi * direction)
    fwd_s = jax.jvp(lambda s: loss(s, phi0), (s0,), (jnp.ones(()),))[1]
    fwd_phi = jax.jvp(lambda p: loss(s0, p), (phi0,), (direction,))[1]
    for ad, fd in ((g_s, fd_s), (rev_phi, fd_phi), (fwd_s, fd_s), (fwd_phi, fd_phi)):
        assert abs(float(ad - fd)) <= 1e-4 * abs(float(fd)), (float(ad), float(fd))
    np.testing.assert_allclose(fwd_s, g_s, rtol=1e-10)
    np.testing.assert_allclose(fwd_phi, rev_phi, rtol=1e-10)


def test_weno5_derivative_rule_matches_autodiff_of_the_formula():
    """``one_sided``'s WENO5 derivatives have a closed-form derivative rule: their values are the
    formula's bit for bit, and the first derivatives (forward and reverse) equal autodiff of the
    formula, on a smooth field and on one with kinks (float64); so does a second derivative where
    it is not roundoff."""
    n, h = 16, 1.0 / 16
    x = _cells((n, n), h)
    fields = (
        jnp.sqrt((x[..., 0] - 0.45) ** 2 + (x[..., 1] - 0.55) ** 2) - 0.3,
        jnp.abs(x[..., 0] - 0.5) - jnp.abs(x[..., 1] - 0.4) + 0.1 * jnp.sin(9.0 * x[..., 1]),
    )
    # not linear along either axis: WENO5 of differences shifted by a constant shifts by it, so
    # a direction linear along the axis would test only that the partials sum to one
    direction = jnp.cos(3.0 * x[..., 0]) * jnp.sin(5.0 * x[..., 1] + 0.2)
    weight = jnp.sin(4.0 * x[..., 0] + 1.0)

    def formula(q, axis):
        d = jnp.diff(ls._pad_linear(q, axis, 3), axis=axis) / h
        v = [jax.lax.slice_in_dim(d, k, k + n, axis=axis) for k in range(6)]
        return ls._weno5(*v[:5]), ls._weno5(v[5], v[4], v[3], v[2], v[1])

    def checks(fn, q):
        loss = lambda q: sum(jnp.sum(w * o) for w, o in zip((weight, direction), fn(q)))
        primal, tangent = jax.jvp(fn, (q,), (direction,))
        hvp = jax.jvp(jax.grad(loss), (q,), (direction,))[1]
        return fn(q), primal, tangent, jax.grad(loss)(q), hvp

    second = 0
    for axis in (0, 1):
        rule = jax.jit(lambda q, axis=axis: checks(lambda r: ls.one_sided(r, axis, h), q))
        ref = jax.jit(lambda q, axis=axis: checks(lambda r: formula(r, axis), q))
        for i, q in enumerate(fields):
            (value, primal, tangent, grad, hvp), (value_ref, _, tangent_ref, grad_ref, hvp_ref) = (
                rule(q),
                ref(q),
            )
            # the value, and the value the derivative rule returns with its tangent
            for a, p, b in zip(value, primal, value_ref):
                assert np.array_equal(a, b)
                np.testing.assert_allclose(p, b, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(b))))
            for got, want in zip((*tangent, grad), (*tangent_ref, grad_ref)):
                scale = float(jnp.max(jnp.abs(want)))
                assert scale > 0
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-11 * scale)
            # The kinked field is piecewise linear along axis 0: there the second derivative is
            # roundoff (0.03 against a gradient of 50) and neither side computes it exactly.
            if (i, axis) != (1, 0):
                scale = float(jnp.max(jnp.abs(hvp_ref)))
                assert scale > 10
                np.testing.assert_allclose(hvp, hvp_ref, rtol=0, atol=1e-10 * scale)
                second += 1
    assert second == 3


def test_rk3_derivative_rule_matches_autodiff_of_the_stages():
    """``rk3`` runs its stages unrolled and differentiates a scan of them: the value is the
    unrolled arithmetic bit for bit (the derivative program's value equals it to roundoff), and forward and reverse derivatives (with respect to the
    field and a speed passed as an argument, next to a boolean mask, or closed over in a scan
    under jacfwd) equal autodiff of the unrolled stages."""
    n, h, dt = 16, 1.0 / 16, 0.01
    x = _cells((n, n), h)
    phi0 = jnp.sqrt((x[..., 0] - 0.45) ** 2 + (x[..., 1] - 0.55) ** 2) - 0.3
    speed0 = -0.4 * (1.0 + x[..., 0])
    mask = x[..., 1] > 0.5
    sp = jnp.full(2, h)

    def rate(q, s, m):
        return jnp.where(m, 0.5, 1.0) * ls.motion_rate(q, sp, s)

    def unrolled(q, s):
        k1 = rate(q, s, mask)
        k2 = rate(q + dt * k1, s, mask)
        k3 = rate(q + 0.25 * dt * (k1 + k2), s, mask)
        return q + dt / 6.0 * (k1 + k2 + 4.0 * k3)

    def stepped(q, s):
        return ls.rk3(rate, q, dt, s, mask)

    assert np.array_equal(jax.jit(stepped)(phi0, speed0), jax.jit(unrolled)(phi0, speed0))
    direction = (jnp.cos(3.0 * x[..., 0]) * x[..., 1], 0.1 * jnp.sin(5.0 * x[..., 1]))
    primal, tan = jax.jit(lambda q, s: jax.jvp(stepped, (q, s), direction))(phi0, speed0)
    value_ref, tan_ref = jax.jit(lambda q, s: jax.jvp(unrolled, (q, s), direction))(phi0, speed0)
    # the rule's scanned stages return the unrolled stages' value with the tangent
    np.testing.assert_allclose(primal, value_ref, rtol=0, atol=1e-14 * float(jnp.max(jnp.abs(value_ref))))
    scale = float(jnp.max(jnp.abs(tan_ref)))
    assert scale > 0
    np.testing.assert_allclose(tan, tan_ref, rtol=0, atol=1e-12 * scale)
    weight = jnp.sin(4.0 * x[..., 0] + 1.0)
    grads = jax.jit(jax.grad(lambda q, s: jnp.sum(weight * stepped(q, s)), argnums=(0, 1)))(phi0, speed0)
    refs = jax.jit(jax.grad(lambda q, s: jnp.sum(weight * unrolled(q, s)), argnums=(0, 1)))(phi0, speed0)
    for g, r in zip(grads, refs):
        np.testing.assert_allclose(g, r, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(r))))

    # the same rate closing over the speed and over a mask made inside the trace, in a scan,
    # under jacfwd (a closed-over boolean once leaked into the derivative rule there)
    def closing(q, s):
        m = q > -1.0  # all true: the same rate as ``stepped``'s

        def body(p, _):
            return ls.rk3(lambda r: jnp.where(m & mask, 0.5, 1.0) * ls.motion_rate(r, sp, s), p, dt), None

        return jax.lax.scan(body, q, None, length=2)[0]

    def twice(q, s):
        return unrolled(unrolled(q, s), s)

    probe = jnp.cos(2.0 * x[..., 1])
    jac = jax.jit(jax.jacfwd(lambda c, q: jnp.sum(probe * closing(q, c * speed0))))(1.0, phi0)
    jac_ref = jax.jit(jax.jacfwd(lambda c, q: jnp.sum(probe * twice(q, c * speed0))))(1.0, phi0)
    np.testing.assert_allclose(jac, jac_ref, rtol=1e-12)
