"""Gradient checks shared by the phenomena's tests: reverse and forward mode against central
differences in float64."""

import jax
import jax.numpy as jnp


def assert_matches_central_differences(loss, theta0, steps, rtol=1e-4):
    """Assert that ``jax.grad(loss)`` and a ``jax.jvp`` per coordinate of the scalar ``loss`` at
    ``theta0`` (1D, float64, the loss's units per parameter unit) each equal the central difference
    with step ``steps[i]`` (the parameter's units) to ``rtol`` relative.

    The differences take the loss from the JVP program, whose primal output is the forward's
    (``test_levelset`` and ``test_grid`` check it for the level set's and the sampler's derivative
    rules): these tests are bound by compile time, and a separate forward program would be a third
    compilation.
    """
    rev = jax.jit(jax.grad(loss))(theta0)
    jvp = jax.jit(lambda theta, e: jax.jvp(loss, (theta,), (e,)))
    for i, h in enumerate(steps):
        e = jnp.zeros_like(theta0).at[i].set(1.0)
        fd = (jvp(theta0 + h * e, e)[0] - jvp(theta0 - h * e, e)[0]) / (2 * h)
        fwd = jvp(theta0, e)[1]
        assert abs(float(rev[i] - fd)) <= rtol * abs(float(fd)), (i, float(rev[i]), float(fd))
        assert abs(float(fwd - fd)) <= rtol * abs(float(fd)), (i, float(fwd), float(fd))
