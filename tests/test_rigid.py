"""Rigid dynamics (jaxerode.rigid): free fall, resting contact, friction on a slope, rolling,
torque-free spin (against Euler's equations solved by scipy), splitting (against trimesh's mass
properties of each piece's mesh), and gradients against float64 central differences."""

import functools
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxerode import bodies as B
from jaxerode import rigid as R
from jaxerode._frame import Frame
from jaxerode._grid import Grid


def box_phi(n, h, half):
    """Exact signed distance of a box of half-sizes ``half`` centred in an ``n``-cell grid."""
    d = len(half)
    x = (np.arange(n) + 0.5) * h - n * h / 2
    pts = np.stack(np.meshgrid(*[x] * d, indexing="ij"))
    q = np.abs(pts) - np.asarray(half).reshape((d,) + (1,) * d)
    return np.linalg.norm(np.maximum(q, 0), axis=0) + np.minimum(q.max(0), 0)


def ball_phi(n, h, radius, d):
    x = (np.arange(n) + 0.5) * h - n * h / 2
    pts = np.stack(np.meshgrid(*[x] * d, indexing="ij"))
    return np.sqrt(np.sum(pts**2, axis=0)) - radius


def one_body(phi, h, position, kind="dynamic", density=1000.0, **kw):
    n = phi.shape[0]
    d = phi.ndim
    stack = B.empty(1, phi.shape)
    stack, _ = B.add_body(
        stack,
        phi,
        h,
        origin=(-n * h / 2,) * d,
        frame=Frame.make(d, position),
        density=density,
        kind=kind,
        **kw,
    )
    return stack


@functools.partial(jax.jit, static_argnames=("config", "grid", "steps"))
def simulate(bodies, params, gravity, dt, config, grid, steps):
    """``steps`` rigid steps; the centre of mass after each."""

    def one(b, _):
        b = R.advance(b, params, config, dt, gravity, grid)
        return b, R.motion_of(b).centre[0]

    return jax.lax.scan(one, bodies, None, length=steps)


H = 0.01  # body cell (m)
BOX2 = box_phi(24, H, (0.06, 0.04))
GRID2 = Grid((50, 50), (0.02, 0.02), periodic=(True, False))
CONTACT = R.make_params(timeconst=0.004, friction=0.5, slip_speed=1e-4)
G = 9.81


def test_free_fall_matches_the_analytic_trajectory():
    b = one_body(BOX2, H, (0.5, 0.5), velocity=(0.3, 1.0), angular_velocity=2.0)
    g = jnp.array([0.0, -G])
    cfg = R.RigidConfig(substeps=4, walls=False)
    out, path = simulate(b, CONTACT, g, 1e-3, cfg, GRID2, 300)
    t = 1e-3 * np.arange(1, 301)
    want = np.stack([0.5 + 0.3 * t, 0.5 + 1.0 * t - 0.5 * G * t**2], -1)
    disp = np.abs(want - want[0]).max()
    assert np.abs(np.asarray(path) - want).max() < 1e-4 * disp
    angle = np.arctan2(float(out.frame.rotation[0, 1, 0]), float(out.frame.rotation[0, 0, 0]))
    assert abs(angle - 0.6) < 1e-9
    assert np.allclose(np.asarray(out.velocity[0]) - [0, 0], [0.3, 1.0 - G * 0.3], rtol=1e-9)


def test_a_box_rests_on_the_ground_without_jitter_or_sinking():
    # started touching; it settles by about g tau^2 and then stays
    b = one_body(BOX2, H, (0.5, 0.04))
    _, path = simulate(b, CONTACT, jnp.array([0.0, -G]), 1e-3, R.RigidConfig(substeps=8), GRID2, 1000)
    y = np.asarray(path)[:, 1]
    assert np.ptp(y) < 0.1 * H
    assert np.ptp(y[100:]) < 1e-3 * H  # no jitter once settled
    assert abs(np.asarray(path)[-1, 0] - 0.5) < 1e-6


@pytest.mark.parametrize("ratio", [0.8, 0.95, 1.05, 1.25])
def test_a_block_on_a_slope_slides_only_past_the_friction_angle(ratio):
    """A slope of angle theta as tilted gravity over a flat floor: the block stays for tan(theta) <
    mu (moves less than a tenth of a cell in 1 s) and slides at g (sin - mu cos) above it."""
    mu = 0.5
    theta = np.arctan(mu * ratio)
    g = G * jnp.array([np.sin(theta), -np.cos(theta)])
    b = one_body(BOX2, H, (0.5, 0.0399))
    _, path = simulate(b, CONTACT, g, 1e-3, R.RigidConfig(substeps=8), GRID2, 1000)
    x = np.asarray(path)[:, 0]
    if ratio < 1:
        assert abs(x[-1] - x[0]) < 0.1 * H
    else:
        t = 1e-3 * np.arange(1, 1001)
        late = t > 0.3
        accel = 2 * np.polyfit(t[late], x[late], 2)[0]
        want = G * (np.sin(theta) - mu * np.cos(theta))
        assert abs(accel - want) < 0.02 * want


def test_a_ball_rolls_down_a_slope_at_five_sevenths_g_sin():
    n, h, r = 16, 0.01, 0.06
    ball = ball_phi(n, h, r, 3)
    theta = 0.25
    g = G * jnp.array([np.sin(theta), -np.cos(theta), 0.0])
    grid = Grid((20, 20, 20), (0.05, 0.05, 0.05), periodic=(True, False, True))
    b = one_body(ball, h, (0.5, r - 1e-4, 0.5))
    cfg = R.RigidConfig(substeps=8, contact_points=2048)
    params = R.make_params(timeconst=0.01, friction=0.8, slip_speed=1e-4)
    _, path = simulate(b, params, g, 1e-3, cfg, grid, 600)
    t = 1e-3 * np.arange(1, 601)
    late = t > 0.2
    accel = 2 * np.polyfit(t[late], np.asarray(path)[late, 0], 2)[0]
    want = 5.0 / 7.0 * G * np.sin(theta)
    assert abs(accel - want) < 0.02 * want


BOX3 = box_phi(20, H, (0.07, 0.045, 0.025))


def euler_equations(inertia, w0, times):
    i1, i2, i3 = inertia

    def rhs(_, w):
        return [(i2 - i3) * w[1] * w[2] / i1, (i3 - i1) * w[2] * w[0] / i2, (i1 - i2) * w[0] * w[1] / i3]

    return solve_ivp(rhs, (0, times[-1]), w0, t_eval=times, rtol=1e-11, atol=1e-12).y.T


@pytest.mark.parametrize("axis", ["major", "intermediate"])
def test_torque_free_spin_keeps_its_momentum_and_flips_about_the_intermediate_axis(axis):
    """Against Euler's equations for the grid's own inertia (scipy, tight tolerances): an
    intermediate-axis spin flips (Dzhanibekov) at the time they say; the angular momentum is kept."""
    w0 = np.array([0.05, 10.0, 0.02]) if axis == "intermediate" else np.array([0.05, 0.02, 10.0])
    b = one_body(BOX3, H, (0.5, 0.5, 0.5), angular_velocity=w0)
    grid = Grid((20, 20, 20), (0.05,) * 3)
    cfg = R.RigidConfig(substeps=1, walls=False)
    dt, steps = 2e-3, 1000

    @jax.jit
    def run(b):
        def one(b, _):
            b = R.advance(b, CONTACT, cfg, dt, jnp.zeros(3), grid)
            return b, (R.momenta(b)[1][0], b.frame.rotation[0].T @ b.angular_velocity[0])

        return jax.lax.scan(one, b, None, length=steps)

    _, (momentum, w_body) = run(b)
    momentum = np.asarray(momentum)
    assert np.abs(momentum - momentum[0]).max() < 0.01 * np.linalg.norm(momentum[0])
    inertia = np.diag(np.asarray(R.motion_of(b).inertia_body[0]))
    want = euler_equations(inertia, w0, dt * np.arange(1, steps + 1))
    assert np.abs(np.asarray(w_body) - want).max() < 1e-3 * 10.0
    if axis == "intermediate":
        assert want[:, 1].min() < -9.0 and np.asarray(w_body)[:, 1].min() < -9.0  # it flipped
    else:
        assert np.asarray(w_body)[:, 2].min() > 9.9


DUMBBELL = """
[grid]
shape = [12, 8, 8]
size = [0.48, 0.32, 0.32]
[time]
frames = 1
frame_dt = 0.01
[fluid]
gravity = [0.0, 0.0, 0.0]
[boundaries]
x_lower = "periodic"
x_upper = "periodic"
[[bodies]]
name = "dumbbell"
cells = [64, 32, 32]
spacing = 0.005
position = [0.24, 0.16, 0.16]
rotation = [0.3, 0.2, 0.1]
velocity = [0.2, -0.1, 0.05]
angular_velocity = [0.5, 1.5, -2.0]
kind = "dynamic"
density = 2500.0
shape = { type = "union", shapes = [
  { type = "sphere", centre = [-0.08, 0.0, 0.0], radius = 0.05 },
  { type = "sphere", centre = [0.08, 0.0, 0.0], radius = 0.045 },
  { type = "capsule", a = [-0.08, 0.0, 0.0], b = [0.08, 0.0, 0.0], radius = 0.02 } ] }
[split]
min_cells = 4
"""


def test_a_dumbbell_whose_bar_is_dissolved_becomes_two_bodies():
    """Equation (6) and equations (3)-(5) for the pieces, against trimesh on each piece's mesh."""
    import trimesh  # noqa: F401

    from scipy import ndimage

    from jaxerode import _topology, meshes
    from jaxerode.outputs import body_view
    from jaxerode.scene import parse_scene

    scene = parse_scene(tomllib.loads(DUMBBELL), "dumbbell.toml")
    bodies = scene.state.bodies
    # dissolve the bar: cut out a slab |x| < 0.02 of the body's own coordinates
    x_local = np.asarray(bodies.local_points())[0, ..., 0]
    phi = np.maximum(np.asarray(bodies.phi[0]), 0.02 - np.abs(x_local))
    state = scene.state
    state = state.__class__(
        **{**vars(state), "bodies": B.Bodies(**{**vars(bodies), "phi": bodies.phi.at[0].set(phi)})}
    )
    before = state.bodies
    p_before, l_before = (np.asarray(a).sum(0) for a in R.momenta(before))
    m_before = float(R.motion_of(before).mass[0])

    scene2, state2, events = _topology.split_bodies(scene, state, 1)
    after = state2.bodies
    assert len(events) == 1 and [n for n, _, _ in events[0].pieces] == ["dumbbell", "dumbbell.1"]
    assert int(np.sum(np.asarray(after.active))) == 2
    motion = R.motion_of(after)
    live = np.flatnonzero(np.asarray(after.active))
    assert abs(float(np.asarray(motion.mass)[live].sum()) - m_before) < 0.005 * m_before
    # equation (6): each piece moves with the parent's rigid velocity at its centre of mass
    v0 = np.asarray(before.velocity[0])
    w0 = np.asarray(before.angular_velocity[0])
    x0 = np.asarray(before.frame.translation[0])
    for i in live:
        c = np.asarray(motion.centre[i])
        assert np.allclose(np.asarray(motion.velocity[i]), v0 + np.cross(w0, c - x0), atol=1e-5)
        assert np.allclose(np.asarray(after.angular_velocity[i]), w0, atol=1e-12)
        # mass properties against trimesh's on the piece's own mesh
        phi_i, grid_i, frame_i = body_view(after, int(i))
        # the piece's level set at twice the resolution (cubic), so that the mesh's own error
        # (marching cubes cuts inside a convex surface) is well under the 1% compared
        fine = ndimage.zoom(phi_i, 2, order=3, mode="nearest", grid_mode=True)
        h2 = tuple(0.5 * np.asarray(grid_i.spacing))
        mesh = meshes.marching_cubes(fine, Grid(fine.shape, h2, grid_i.origin), frame_i)
        assert mesh.is_watertight
        mesh.density = 2500.0
        assert abs(float(motion.mass[i]) - mesh.mass) < 0.01 * mesh.mass
        assert np.linalg.norm(np.asarray(motion.centre[i]) - mesh.center_mass) < 0.01 * 0.05
        inertia = np.asarray(R.motion_of(after).inertia_body[i])
        r = np.asarray(after.frame.rotation[i])
        world = r @ inertia @ r.T
        assert np.abs(world - mesh.moment_inertia).max() < 0.01 * np.abs(mesh.moment_inertia).max()
    p_after, l_after = (np.asarray(a).sum(0) for a in R.momenta(after))
    assert np.linalg.norm(p_after - p_before) < 0.01 * np.linalg.norm(p_before)
    assert np.linalg.norm(l_after - l_before) < 0.01 * np.linalg.norm(l_before)
    assert [b.name for b in scene2.bodies] == ["dumbbell", "dumbbell.1"]
    assert scene2.bodies[1].parent == "dumbbell"


SLIDE = """
[grid]
shape = [24, 12]
size = [0.48, 0.24]
[time]
frames = 4
frame_dt = 0.05
dt = 0.0025
[fluid]
gravity = [0.0, -9.81]
[[bodies]]
name = "box"
cells = [16, 12]
spacing = 0.01
position = [0.15, 0.0395]
velocity = [0.5, 0.0]
angular_velocity = 0.0
kind = "dynamic"
density = 2000.0
shape = { type = "box", half_size = [0.06, 0.04] }
[rigid]
substeps = 4
timeconst = 0.01
friction = 0.3
"""


@pytest.fixture(scope="module")
def slide():
    from jaxerode.scene import parse_scene

    return parse_scene(tomllib.loads(SLIDE), "slide.toml")


def test_gradients_through_rigid_motion_with_contact_and_coupling(slide):
    """20 steps of a box sliding on the floor in the fluid (buoyancy, its velocity the fluid's
    boundary condition, friction): d/d(density, friction, initial velocity) of a loss on its pose,
    forward and reverse, against float64 central differences."""
    import equinox as eqx

    from jaxerode import _world as world

    config = slide.config
    start = eqx.tree_at(lambda s: s.dt, slide.state, jnp.asarray(2e-3))

    def loss(x):
        rho, mu, v = x
        b = start.bodies
        b = eqx.tree_at(lambda b: (b.density, b.velocity), b, (b.density * rho, b.velocity.at[0, 0].set(v)))
        params = eqx.tree_at(lambda p: p.rigid.friction, slide.params, mu)
        s = world.rollout(eqx.tree_at(lambda s: s.bodies, start, b), params, config, 20)
        m = R.motion_of(s.bodies)
        return m.centre[0, 0] + 3.0 * m.centre[0, 1] + 0.1 * s.bodies.angular_velocity[0, 0]

    x0 = jnp.array([1.0, 0.3, 0.5])
    f = jax.jit(loss)
    reverse = np.asarray(jax.jit(jax.grad(loss))(x0))
    forward = np.asarray(jax.jit(jax.jacfwd(loss))(x0))
    for i in range(3):
        e = 1e-5 * max(1.0, abs(float(x0[i])))
        step = jnp.zeros(3).at[i].set(e)
        fd = float(f(x0 + step) - f(x0 - step)) / (2 * e)
        scale = max(abs(fd), 1e-3 * np.abs(forward).max())
        assert abs(reverse[i] - fd) < 1e-4 * scale, (i, reverse[i], fd)
        assert abs(forward[i] - fd) < 1e-4 * scale, (i, forward[i], fd)
    assert abs(forward[1]) > 1e-4 and abs(forward[2]) > 1e-3  # friction and velocity matter


def test_the_friction_constant_is_fitted_from_a_run_pose(slide, tmp_path):
    """A run at friction 0.3 writes its frames; the box's pose in the last frame file is the
    target; the fit starts at a third of the truth."""
    from fitting import Problem, Target, fit
    from jaxerode import simulate

    simulate.run(slide, tmp_path / "run", progress=False)
    frame = tmp_path / "run" / "frames" / "frame_00004.npz"
    target = Target.from_file(frame, None, slide.state.bodies, 0, body="box", mesh_as="pose")
    assert target.kind == "pose" and target.time == pytest.approx(0.2)
    problem = Problem(slide, {"rigid.friction": 0.1}, [target])
    result = fit(problem)
    mu = float(result.values["rigid.friction"])
    assert abs(mu - 0.3) < 0.01 * 0.3, result.message
    assert result.converged


def test_figure_2_the_block_splits_into_two_halves_that_fall_and_turn(tmp_path):
    """The pillars example as it ships (2D): the block is cut through, splits into exactly two
    bodies, and each falls off its pillar and turns its own way."""
    from jaxerode import simulate
    from jaxerode.scene import parse_scene

    path = "examples/pillars/scene.toml"
    with open(path, "rb") as f:
        raw = tomllib.load(f)
    raw["output"]["video"] = False
    scene = parse_scene(raw, path, base_dir="examples/pillars")
    summary = simulate.run(scene, tmp_path, progress=False)
    assert summary["status"] == "complete"
    (split,) = summary["splits"]
    assert split["parent"] == "block" and [p["name"] for p in split["pieces"]] == ["block", "block.1"]
    m0, m1 = (p["mass"] for p in split["pieces"])
    assert abs(m0 - m1) < 0.05 * m0  # the notch is in the middle
    assert [b["name"] for b in summary["bodies"]][-1] == "block.1"
    last = np.load(tmp_path / "frames" / "frame_00030.npz")
    pillar_top = 0.2
    turns = []
    for name in ("block", "block.1"):
        assert summary["per_frame"][-1]["bodies"][name]["centre"][1] < pillar_top - 0.1  # on the floor
        r = last[f"bodies/{name}/rotation"]
        turns.append(np.arctan2(r[1, 0], r[0, 0]))
    assert min(abs(a) for a in turns) > 0.5 and turns[0] * turns[1] < 0  # each turned, its own way
    # the pillars stayed
    assert np.allclose(last["bodies/left_pillar/translation"], [0.27, 0.1])
    assert (tmp_path / "contours" / "frame_00030.svg").read_text().count("M") >= 4


TWO_PIECES = """
[grid]
shape = [24, 16]
size = [0.48, 0.32]
[time]
frames = 4
frame_dt = 0.02
[fluid]
gravity = [0.0, -9.81]
[solids]
capacity = 1
[[bodies]]
name = "rock"
cells = [24, 8]
spacing = 0.01
position = [0.24, 0.1]
kind = "dynamic"
density = 2000.0
angular_velocity = 1.0
shape = { type = "union", shapes = [
  { type = "box", centre = [-0.06, 0.0], half_size = [0.04, 0.03] },
  { type = "box", centre = [0.07, 0.0], half_size = [0.03, 0.03] } ] }
[rigid]
timeconst = 0.01
[split]
min_cells = 4
"""


def test_split_pieces_survive_a_resume(tmp_path):
    """A body in two pieces splits after frame 1, growing the stack (capacity 1 -> 2); a run
    stopped after frame 2 and resumed ends where an uninterrupted run ends."""
    from jaxerode import simulate
    from jaxerode.scene import parse_scene

    scene = parse_scene(tomllib.loads(TWO_PIECES), "two.toml")
    whole = simulate.run(scene, tmp_path / "whole", progress=False)
    assert [s["pieces"][1]["name"] for s in whole["splits"]] == ["rock.1"] and whole["splits"][0][
        "frame"
    ] == 1
    simulate.run(scene, tmp_path / "part", progress=False, frames=2)
    resumed = simulate.run(scene, tmp_path / "part", progress=False, resume=True)
    assert resumed["resumed_from"] == 2 and resumed["splits"] == whole["splits"]
    assert [b["name"] for b in resumed["bodies"]] == ["rock", "rock.1"]
    a = np.load(tmp_path / "whole" / "frames" / "frame_00004.npz")
    b = np.load(tmp_path / "part" / "frames" / "frame_00004.npz")
    for name in ("rock", "rock.1"):
        for key in ("translation", "rotation", "phi"):
            np.testing.assert_allclose(
                b[f"bodies/{name}/{key}"], a[f"bodies/{name}/{key}"], rtol=0, atol=1e-6
            )
