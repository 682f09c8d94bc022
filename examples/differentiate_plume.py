"""Differentiate a whole smoke simulation with respect to a physical constant.

A buoyant smoke puff rises past a disc for 20 steps; the loss is the smoke's mean height at the
end. `jax.grad` gives d(loss)/d(alpha) for the buoyancy constant alpha through every advection,
buoyancy, viscosity, projection and diffusion step; the script compares it with a central finite
difference. Then the same loss's gradient with respect to the whole initial smoke field, one
reverse pass: where a little more smoke at the start would raise the final mean height, drawn
beside the puff before and after (``--picture``). Runs in float64 (for the comparison) in a few
minutes on a 2-core CPU, most of it compiling.

    python examples/differentiate_plume.py [--picture plume_gradient.png]
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

import jaxerode as je

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--picture", help="write the initial smoke, final smoke and gradient map here (PNG)")
args = parser.parse_args()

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


def final_smoke(alpha, smoke0):
    """The smoke after 20 steps, for buoyancy constant ``alpha`` and initial smoke ``smoke0``."""
    params = je.make_params(
        config, gravity=[0.0, -9.81], buoyancy_density=alpha, viscosity=1e-4, kappa={"smoke": 1e-4}
    )
    start = je.make_state(config, scalars={"smoke": smoke0}, dt=0.01)
    return je.rollout(start, params, config, 20).scalars["smoke"]


def mean_height(alpha, smoke0=puff):
    """Smoke-weighted mean height (m) after 20 steps."""
    smoke = final_smoke(alpha, smoke0)
    return jnp.sum(smoke * x[..., 1]) / jnp.sum(smoke)


alpha = -0.05  # negative: the smoke is lighter than the air and rises
loss, grad = jax.jit(jax.value_and_grad(mean_height))(alpha)
h = 1e-5
fd = (mean_height(alpha + h) - mean_height(alpha - h)) / (2 * h)
print(f"mean height after 20 steps: {float(loss):.5f} m")
print(f"d height / d alpha: autodiff {float(grad):.6e}, central difference {float(fd):.6e}")
print(f"relative difference: {abs(float(grad) - float(fd)) / abs(float(fd)):.1e}")

# The gradient with respect to every cell of the initial smoke: one reverse pass of the same
# rollout (units: m per unit of smoke concentration in a cell).
sensitivity = jax.jit(jax.grad(mean_height, argnums=1))(alpha, puff)
print(f"d height / d initial smoke: from {float(sensitivity.min()):.3e} to {float(sensitivity.max()):.3e}")

if args.picture:
    import imageio.v3 as iio

    final = final_smoke(alpha, puff)
    solid = np.asarray(config.obstacles[0].signed_distance(x, 0.0)) < 0  # the disc, drawn grey

    def panel(values, name, low, high):
        rgb = je.colormap(np.asarray(values), name, low, high)
        rgb[solid] = (128, 128, 128)
        return np.repeat(np.repeat(rgb.transpose(1, 0, 2)[::-1], 6, 0), 6, 1)  # y up, 6 px a cell

    top = float(puff.max())
    m = float(np.abs(sensitivity).max())
    gap = np.full((48 * 6, 6, 3), 255, np.uint8)
    parts = [panel(puff, "inferno", 0, top), gap, panel(final, "inferno", 0, top), gap]
    image = np.concatenate(parts + [panel(sensitivity, "coolwarm", -m, m)], axis=1)
    iio.imwrite(args.picture, image)
    print(f"wrote {args.picture}")
