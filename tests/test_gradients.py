"""Gradients through the step: reverse and forward mode against float64 central differences."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxerode as je

STEPS = 10


@functools.cache
def smoke_problem(advection="maccormack_unclamped"):
    """Buoyant smoke and heat around a disc in a closed box, tight solver tolerances so that the
    finite differences see the derivative and not the solver's stopping rule."""
    n = 24
    g = je.Grid((n, n), 1.0 / n)
    cfg = je.Config(
        g,
        scalars=(je.ScalarField("smoke"), je.ScalarField("temperature")),
        obstacles=(je.Obstacle("sphere", (0.5, 0.55), (0.12,)),),
        buoyancy_density="smoke",
        buoyancy_temperature="temperature",
        viscosity=True,
        advection=advection,
        pressure=je.PressureConfig(rtol=1e-13, max_iterations=400),
        diffusion_rtol=1e-13,
    )
    x = g.cell_centres()
    smoke0 = jnp.exp(-jnp.sum((x - jnp.array([0.5, 0.2])) ** 2, -1) / 0.01)
    temp0 = 2.0 * smoke0
    params = je.make_params(
        cfg,
        gravity=[0.0, -9.81],
        buoyancy_density=0.05,
        buoyancy_temperature=0.3,
        viscosity=1e-3,
        kappa={"smoke": 2e-3, "temperature": 5e-3},
    )
    state = je.make_state(cfg, scalars={"smoke": smoke0, "temperature": temp0}, dt=0.02)
    weight = jnp.sin(3.0 * x[..., 0]) * x[..., 1]  # a loss that sees where the smoke went

    def loss(alpha, kappa, smoke_init):
        p = eqx.tree_at(lambda p: (p.buoyancy_temperature, p.kappa["smoke"]), params, (alpha, kappa))
        s = eqx.tree_at(lambda s: s.scalars["smoke"], state, smoke_init)
        out = je.rollout(s, p, cfg, STEPS, chunk=5)
        return jnp.sum(out.scalars["smoke"] * weight) + 0.1 * jnp.sum(out.u[1] ** 2)

    args = (params.buoyancy_temperature, params.kappa["smoke"], smoke0)
    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
    jvp = jax.jit(lambda a, d: jax.jvp(loss, a, d)[1])
    return jax.jit(loss), grad, jvp, args


def _direction():
    *_, (_, _, smoke0) = smoke_problem()
    # a perturbation of the initial smoke where there is smoke
    d = jax.random.normal(jax.random.PRNGKey(1), smoke0.shape) * smoke0
    return (jnp.asarray(0.7), jnp.asarray(1e-3), d)


def _central_difference(loss, args, direction, h):
    plus = loss(*[a + h * d for a, d in zip(args, direction)])
    minus = loss(*[a - h * d for a, d in zip(args, direction)])
    return (plus - minus) / (2 * h)


@pytest.mark.parametrize(
    "advection", [pytest.param("maccormack_unclamped", marks=pytest.mark.slow), "semi_lagrangian"]
)
def test_gradient_matches_central_differences(advection):
    """Along the buoyancy, the diffusivity and the initial smoke in turn: reverse and forward mode
    against central differences (relative 1e-4) and each other (1e-8). One test for the three, so
    that one process compiles the programs once (parametrised, pytest-xdist's workers compiled
    them each)."""
    loss, grad, jvp, args = smoke_problem(advection)
    full = _direction()
    gradient = grad(*args)
    for index, which in enumerate(("buoyancy", "kappa", "initial_field")):
        direction = tuple(d if i == index else jnp.zeros_like(d) for i, d in enumerate(full))
        reverse = sum(jnp.vdot(g, d) for g, d in zip(gradient, direction))
        forward = jvp(args, direction)
        fd = _central_difference(loss, args, direction, 1e-5)

        assert np.isfinite(float(reverse)) and abs(float(fd)) > 1e-8, which
        np.testing.assert_allclose(float(reverse), float(fd), rtol=1e-4, err_msg=which)
        np.testing.assert_allclose(float(forward), float(fd), rtol=1e-4, err_msg=which)
        np.testing.assert_allclose(float(forward), float(reverse), rtol=1e-8, err_msg=which)
