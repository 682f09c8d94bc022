"""Orders of accuracy, each a least-squares slope of log(error) against log(h) over three or more
resolutions (two points give an order that one noisy error can fake): WENO5 and ENO2 derivatives,
a level set moved by a normal speed, a scalar carried by a uniform flow, and implicit diffusion
against the heat kernel. Float64 (tests/conftest.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxerode as je
from jaxerode import levelset
from jaxerode._diffusion import diffuse_scalar
from jaxerode._fluid.advect import advect_cells


def observed_order(sizes, errors) -> float:
    """The slope of ``log(error)`` against ``log(1 / size)``: the order ``p`` of ``error ~ h^p``."""
    h = 1.0 / np.asarray(sizes, float)
    return float(np.polyfit(np.log(h), np.log(np.asarray(errors, float)), 1)[0])


def test_observed_order_reads_the_slope():
    assert observed_order([10, 20, 40], [1e-2, 2.5e-3, 6.25e-4]) == pytest.approx(2.0)
    # one point off the line moves the fit less than it moves a two-point ratio
    assert observed_order([10, 20, 40, 80], [1e-2, 2.5e-3, 1e-3, 1.5625e-4]) == pytest.approx(1.95, abs=0.1)


@pytest.mark.parametrize("scheme, order", [("weno5", 4.5), ("eno2", 1.9)])
def test_one_sided_derivatives_converge_at_their_order(scheme, order):
    """Against the exact derivative of a smooth profile, the largest error in the interior. WENO5's
    classic weights lose some order at the profile's critical points: 4.7 over these sizes."""
    errs, sizes = [], [32, 64, 128, 256]
    for n in sizes:
        h = 1.0 / n
        x = (np.arange(n) + 0.5) * h
        phi = jnp.asarray(np.sin(2 * np.pi * x) + 0.3 * np.cos(4 * np.pi * x))
        exact = 2 * np.pi * np.cos(2 * np.pi * x) - 1.2 * np.pi * np.sin(4 * np.pi * x)
        dm, dp = levelset.one_sided(phi, 0, h, scheme)
        # the interior, away from the linear extrapolation at the ends
        k = slice(4, n - 4)
        errs.append(max(np.abs(np.asarray(dm) - exact)[k].max(), np.abs(np.asarray(dp) - exact)[k].max()))
    assert observed_order(sizes, errs) > order, errs


def test_a_level_set_moved_by_a_normal_speed_converges():
    """A circle of radius 0.2 grows at speed 0.1 for 1 s (TVD-RK3, WENO5): the zero level's radius
    against 0.3, at three resolutions with dt proportional to h."""
    errs, sizes = [], [32, 64, 128]
    for n in sizes:
        h = 1.0 / n
        x = (np.arange(n) + 0.5) * h
        X, Y = np.meshgrid(x, x, indexing="ij")
        r = np.hypot(X - 0.5, Y - 0.5)
        phi = jnp.asarray(r - 0.2)
        steps = n // 2
        dt = 1.0 / steps

        def rate(p):
            return levelset.motion_rate(p, (h, h), speed=jnp.full(p.shape, 0.1))

        @jax.jit
        def run(p):
            return jax.lax.fori_loop(0, steps, lambda _, q: levelset.rk3(rate, q, dt), p)

        out = np.asarray(run(phi))
        band = np.abs(r - 0.3) < 2 * h  # where the front is: the field is a distance there
        errs.append(np.sqrt(np.mean((out[band] - (r[band] - 0.3)) ** 2)))
    assert observed_order(sizes, errs) > 1.5, errs


@pytest.mark.parametrize("scheme, order", [("maccormack", 1.9), ("semi_lagrangian", 0.9)])
def test_a_scalar_carried_by_a_uniform_flow_converges(scheme, order):
    """A smooth periodic profile carried by a uniform flow for 0.25 s at CFL number 0.5 (the
    advection stage of the step alone, without a projection to compile at every size)."""
    errs, sizes, t_end = [], [32, 64, 128], 0.25
    for n in sizes:
        g = je.Grid((n, n), 1.0 / n, periodic=(True, True))
        bcs = je.periodic_box(2)
        u = (jnp.full(g.face_shape(0), 1.0), jnp.full(g.face_shape(1), 0.5))
        x = g.cell_centres()
        profile = jnp.sin(2 * jnp.pi * x[..., 0]) * jnp.cos(2 * jnp.pi * x[..., 1])
        steps = int(2 * n * t_end)
        dt = t_end / steps

        @jax.jit
        def run(S, g=g, u=u, steps=steps, dt=dt):
            return jax.lax.fori_loop(0, steps, lambda _, s: advect_cells(s, g, bcs, u, dt, scheme), S)

        exact = jnp.sin(2 * jnp.pi * (x[..., 0] - t_end)) * jnp.cos(2 * jnp.pi * (x[..., 1] - 0.5 * t_end))
        errs.append(float(jnp.sqrt(jnp.mean((run(profile) - exact) ** 2))))
    assert observed_order(sizes, errs) > order, errs


def test_crank_nicolson_diffusion_converges_at_second_order():
    """A periodic cosine mode decays as exp(-kappa (2 pi)^2 t); with dt proportional to h,
    Crank-Nicolson is second order in both (the diffusion stage of the step alone)."""
    errs, sizes = [], [16, 32, 64]
    kappa, t_end = 0.01, 1.0
    for n in sizes:
        g = je.Grid((n, n), 1.0 / n, periodic=(True, True))
        bcs = je.periodic_box(2)
        x = g.cell_centres()
        mode = jnp.cos(2 * jnp.pi * x[..., 0])
        steps = n // 2
        dt = t_end / steps
        open_faces = tuple(jnp.ones(g.face_shape(a)) for a in range(2))

        @jax.jit
        def run(S, g=g, f=open_faces, steps=steps, dt=dt):
            def one(_, s):
                return diffuse_scalar(s, kappa * dt, g, bcs, f, "dye", 0.5, 1e-13, 500)[0]

            return jax.lax.fori_loop(0, steps, one, S)

        exact = np.exp(-kappa * (2 * np.pi) ** 2 * t_end) * mode
        errs.append(float(jnp.max(jnp.abs(run(mode) - exact))))
    assert observed_order(sizes, errs) > 1.9, errs
