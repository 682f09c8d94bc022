"""Differentiate a whole smoke simulation with respect to a physical constant.

A buoyant smoke puff rises past a disc for 20 steps; the loss is the smoke's mean height at the
end. `jax.grad` gives d(loss)/d(alpha) for the buoyancy constant alpha through every advection,
buoyancy, viscosity, projection and diffusion step; the script compares it with a central finite
difference. Runs in float64 (for the comparison) in about a minute on a 2-core CPU.

    python examples/differentiate_plume.py
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp

import jaxerode as je

grid = je.Grid((48, 48), 1.0 / 48)
config = je.Config(
    grid,
    scalars=(je.ScalarField("smoke"),),
    obstacles=(je.Obstacle("sphere", centre=(0.5, 0.6), size=(0.12,)),),
    buoyancy_density="smoke",
    viscosity=True,
    advection="maccormack_unclamped",  # smooth: its derivative is the derivative (see docs)
    pressure=je.PressureConfig(rtol=1e-10),
    diffusion_rtol=1e-10,
)
x = grid.cell_centres()
puff = jnp.exp(-jnp.sum((x - jnp.array([0.45, 0.25])) ** 2, -1) / 0.005)
state = je.make_state(config, scalars={"smoke": puff}, dt=0.01)


def mean_height(alpha):
    """Smoke-weighted mean height (m) after 20 steps, for buoyancy constant ``alpha``."""
    params = je.make_params(
        config, gravity=[0.0, -9.81], buoyancy_density=alpha, viscosity=1e-4, kappa={"smoke": 1e-4}
    )
    smoke = je.rollout(state, params, config, 20).scalars["smoke"]
    return jnp.sum(smoke * x[..., 1]) / jnp.sum(smoke)


alpha = -0.05  # negative: the smoke is lighter than the air and rises
loss, grad = jax.jit(jax.value_and_grad(mean_height))(alpha)
h = 1e-5
fd = (mean_height(alpha + h) - mean_height(alpha - h)) / (2 * h)
print(f"mean height after 20 steps: {float(loss):.5f} m")
print(f"d height / d alpha: autodiff {float(grad):.6e}, central difference {float(fd):.6e}")
print(f"relative difference: {abs(float(grad) - float(fd)) / abs(float(fd)):.1e}")
