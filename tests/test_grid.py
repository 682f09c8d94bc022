"""Grids, stencils, sampling, boundary ghosts, the rollout, and the public API's documentation."""

import inspect
import math

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

import jaxerode as je
from jaxerode import _grid as grid_module
from jaxerode._boundary import fix_normal_velocity, pad_cells, pad_face
from jaxerode._fluid.advect import velocity_on_layout
from jaxerode._fluid.pressure import fluid_fractions, project
from jaxerode._grid import (
    cotangent_buffer,
    divergence,
    laplacian,
    materialise,
    pad_ghosts,
    sample,
    sample_displaced,
    weighted_slices,
)


@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("ndim", [2, 3])
def test_sample_displaced_equals_gather_sampling(ndim, periodic):
    n = 8
    g = je.Grid((n,) * ndim, 0.25, origin=(1.0,) * ndim, periodic=(periodic,) * ndim)
    bcs = je.periodic_box(ndim) if periodic else je.closed_box(ndim)
    key = jax.random.PRNGKey(ndim)
    q = jax.random.normal(key, g.shape)
    qp = pad_cells(q, g, bcs)
    disp = [jax.random.uniform(jax.random.fold_in(key, a), g.shape, minval=-1, maxval=1) for a in range(ndim)]
    x = g.cell_centres()
    points = x + jnp.stack(disp, -1) * jnp.asarray(g.spacing)
    ref, lo_ref, hi_ref = sample(g, qp, g.offsets(None), points, with_bounds=True)
    val, lo, hi = sample_displaced(qp, disp, with_bounds=True)
    np.testing.assert_allclose(val, ref, atol=1e-12)
    np.testing.assert_allclose(lo, lo_ref, atol=1e-12)
    np.testing.assert_allclose(hi, hi_ref, atol=1e-12)


@pytest.mark.parametrize("ndim", [2, 3])
def test_sample_displaced_derivatives_match_central_differences(ndim):
    """The hand-written JVP (per-axis contractions in 3D) against float64 central differences, and
    reverse mode against it (<J v, w> = <v, J^T w>), away from the kinks at integer displacements."""
    key = jax.random.PRNGKey(10 + ndim)
    k = jax.random.split(key, 2 * ndim + 3)
    shape = (6,) * ndim
    qp = jax.random.normal(k[0], tuple(n + 2 for n in shape), jnp.float64)
    disp = [jax.random.uniform(k[1 + a], shape, jnp.float64, 0.1, 0.9) * (-1) ** a for a in range(ndim)]
    dq = jax.random.normal(k[ndim + 1], qp.shape, jnp.float64)
    dd = [jax.random.normal(k[ndim + 2 + a], shape, jnp.float64) for a in range(ndim)]
    f = lambda q, d: sample_displaced(q, d)
    value, jv = jax.jvp(f, (qp, disp), (dq, dd))
    # the derivative rule returns the sampler's value with the tangent
    np.testing.assert_allclose(value, f(qp, disp), rtol=0, atol=1e-14 * float(jnp.max(jnp.abs(f(qp, disp)))))
    h = 1e-6
    fd = (
        f(qp + h * dq, [d + h * e for d, e in zip(disp, dd)])
        - f(qp - h * dq, [d - h * e for d, e in zip(disp, dd)])
    ) / (2 * h)
    np.testing.assert_allclose(jv, fd, rtol=1e-7, atol=1e-8)
    w = jax.random.normal(k[-1], shape, jnp.float64)
    cq, cd = jax.vjp(f, qp, disp)[1](w)
    lhs = float(jnp.vdot(jv, w))
    rhs = float(jnp.vdot(cq, dq) + sum(jnp.vdot(c, e) for c, e in zip(cd, dd)))
    assert abs(lhs - rhs) <= 1e-10 * abs(lhs)


@pytest.mark.parametrize("ndim", [2, 3])
def test_cell_bounds_derivatives_match_central_differences_and_the_chain(ndim):
    """The bounds of the containing cell (MacCormack's clamp) differentiate as the neighbour that
    attains each: where no two neighbours tie, that equals float64 central differences and autodiff
    of the plain min/max chain; reverse mode is its transpose (<J v, w> = <v, J^T w>), also under
    vmap; at a tie the tangent is the first attaining neighbour's (the cell's own value first)."""
    key = jax.random.PRNGKey(20 + ndim)
    k = jax.random.split(key, ndim + 6)
    shape = (5, 4, 6)[:ndim]
    qp = jax.random.normal(k[0], tuple(n + 2 for n in shape), jnp.float64)
    disp = [jax.random.uniform(k[1 + a], shape, jnp.float64, -0.9, 0.9) for a in range(ndim)]
    dq = jax.random.normal(k[ndim + 1], qp.shape, jnp.float64)
    bounds = lambda q: sample_displaced(q, disp, with_bounds=True)[1:]
    chain = lambda q: grid_module._bounds_chain(grid_module.neighbours(q), tuple(s >= 0 for s in disp))
    value, tangent = jax.jvp(bounds, (qp,), (dq,))
    ref_value, ref_tangent = jax.jvp(chain, (qp,), (dq,))
    h = 1e-6
    fd = [(a - b) / (2 * h) for a, b in zip(bounds(qp + h * dq), bounds(qp - h * dq))]
    for got, ref, diff in zip(tangent, ref_tangent, fd):
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got, diff, rtol=1e-7, atol=1e-8)
    np.testing.assert_array_equal(value[0], ref_value[0])
    w = [jax.random.normal(k[ndim + 2 + i], shape, jnp.float64) for i in range(2)]
    ct = jax.vjp(bounds, qp)[1](tuple(w))[0]
    lhs = float(sum(jnp.vdot(t, c) for t, c in zip(tangent, w)))
    assert abs(lhs - float(jnp.vdot(ct, dq))) <= 1e-10 * abs(lhs)
    batched = jax.vmap(lambda q: jax.vjp(bounds, q)[1](tuple(w))[0])(jnp.stack([qp, -qp]))
    np.testing.assert_allclose(batched[0], ct, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(batched[1], jax.vjp(bounds, -qp)[1](tuple(w))[0], rtol=1e-12, atol=1e-12)
    # displacements with a leading axis of their own (the primitive broadcasts it), tangents batched
    two = [jnp.stack([s, -s]) for s in disp]
    lead = lambda q: sample_displaced(q, two, with_bounds=True)[1]
    got = jax.vmap(lambda t: jax.jvp(lead, (qp,), (t,))[1])(jnp.stack([dq, 2.0 * dq, -dq]))
    for m, c in enumerate((1.0, 2.0, -1.0)):
        for j in range(2):
            each = lambda q, j=j: sample_displaced(q, [s[j] for s in two], with_bounds=True)[1]
            np.testing.assert_allclose(got[m, j], jax.jvp(each, (qp,), (c * dq,))[1], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        jax.vmap(lambda t: jax.jvp(bounds, (qp,), (t,))[1][1])(jnp.stack([dq, 2.0 * dq])),
        jnp.stack([tangent[1], 2.0 * tangent[1]]),
        rtol=1e-12,
    )
    flat = jnp.ones_like(qp)  # every neighbour ties: the tangent is the cell's own
    own = grid_module.neighbours(dq)[(0,) * ndim]
    for t in jax.jvp(bounds, (flat,), (dq,))[1]:
        np.testing.assert_array_equal(t, own)


def test_sample_displaced_derivatives_under_vmap_equal_those_of_each_member():
    """The tangent's weighted sum is a primitive with its own transpose and batching rule: batched
    forward mode (as ``jax.jacfwd`` runs it) and reverse mode with a batch that only the
    displacements carry (its transpose sums over the batch) equal the per-member derivatives."""
    key = jax.random.PRNGKey(3)
    k = jax.random.split(key, 6)
    shape = (5, 4)
    qp = jax.random.normal(k[0], (7, 6), jnp.float64)
    disp = [jax.random.uniform(k[1 + a], (3, *shape), jnp.float64, -0.9, 0.9) for a in range(2)]
    dq = jax.random.normal(k[3], (3, 7, 6), jnp.float64)
    f = lambda q, d0, d1: sample_displaced(q, [d0, d1])
    jv = jax.vmap(lambda d0, d1, t: jax.jvp(lambda q: f(q, d0, d1), (qp,), (t,))[1])(*disp, dq)
    loss = lambda q: jnp.sum(jnp.sin(jax.vmap(f, (None, 0, 0))(q, *disp)))
    g = jax.grad(loss)(qp)
    g_each = 0.0
    for m in range(3):
        _, t = jax.jvp(lambda q, m=m: f(q, disp[0][m], disp[1][m]), (qp,), (dq[m],))
        np.testing.assert_allclose(jv[m], t, rtol=1e-12, atol=1e-12)
        g_each = g_each + jax.grad(lambda q, m=m: jnp.sum(jnp.sin(f(q, disp[0][m], disp[1][m]))))(qp)
    np.testing.assert_allclose(g, g_each, rtol=1e-12, atol=1e-12)


def test_weighted_slices_and_its_transpose_equal_plain_slicing():
    """``grid.weighted_slices`` is a primitive with its own transpose (pad once, then slices) and
    batching rule: against the sum of plain slices, whose transpose JAX derives, in value, in
    ``jax.linear_transpose`` (also batched) and in a second derivative; a start outside the array
    is an error naming it."""
    x = jax.random.normal(jax.random.PRNGKey(0), (6, 7, 5), jnp.float64)
    starts, coeffs, shape = [(0, 1, 0), (1, 2, 1), (1, 0, 0)], (0.25, -1.5, 2.0), (5, 4, 4)

    def plain(x):
        return sum(c * x[tuple(slice(i, i + m) for i, m in zip(s, shape))] for s, c in zip(starts, coeffs))

    def prim(x):
        return weighted_slices(x, starts, coeffs, shape)

    np.testing.assert_allclose(jax.jit(prim)(x), plain(x), rtol=1e-14)
    ct = jax.random.normal(jax.random.PRNGKey(1), (3, *shape), jnp.float64)
    got = jax.vmap(lambda c: jax.linear_transpose(prim, x)(c)[0])(ct)
    want = jax.vmap(lambda c: jax.linear_transpose(plain, x)(c)[0])(ct)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-14)
    hess = lambda f: jax.jacfwd(jax.grad(lambda x: jnp.sum(jnp.sin(f(x)) ** 2)))(x)[2, 3]
    np.testing.assert_allclose(hess(prim), hess(plain), rtol=1e-12, atol=1e-13)
    with pytest.raises(ValueError, match=r"start \(2, 0, 0\)"):
        weighted_slices(x, [(2, 0, 0)], (1.0,), shape)


def _pad_axis_by_axis(x, rules, linear=False):
    """numpy reference: one ghost layer per axis, the axes one after another."""
    lead = x.ndim - len(rules)
    for a, (periodic, (s_lo, c_lo), (s_hi, c_hi)) in enumerate(rules):
        ax = lead + a
        first, last = np.take(x, [0], axis=ax), np.take(x, [-1], axis=ax)
        if periodic:
            lo, hi = last, first
        else:
            lo = s_lo * first + (0.0 if linear else c_lo)
            hi = s_hi * last + (0.0 if linear else c_hi)
        x = np.concatenate([lo, x, hi], axis=ax)
    return x


@pytest.mark.parametrize(
    "rules, shape",
    [
        (((False, (-1.0, 0.6), (1.0, 0.0)), (True, (1.0, 0.0), (1.0, 0.0))), (2, 5, 4)),
        (
            (
                (False, (-1.0, 0.6), (0.0, 0.0)),
                (False, (1.0, 0.0), (-1.0, -0.4)),
                (True, (1.0, 0.0), (1.0, 0.0)),
            ),
            (2, 5, 4, 3),
        ),
        (
            (
                (False, (1.0, 0.0), (1.0, 0.0)),
                (False, (-1.0, 1.4), (-1.0, 0.0)),
                (False, (0.0, 0.0), (-1.0, 0.2)),
            ),
            (2, 4, 1, 3),
        ),
    ],
    ids=["2d", "3d-periodic", "3d-size-1-axis"],
)
def test_pad_ghosts_equals_padding_axis_by_axis(rules, shape):
    """``grid.pad_ghosts`` (one gather in 3D, concatenations otherwise; a primitive with its own
    transpose and batching rule) against numpy padding one axis after another: values in float64
    and float32, tangents, the transpose by the dot-product test (<L t, c> = <t, L^T c>), batched
    on the first and on an inner axis, and a ghost of scale 0 beside a NaN keeps only its
    constants. The concatenations (2D, other backends, the transpose) are checked in 3D too."""
    key = jax.random.split(jax.random.PRNGKey(3), 4)
    x = jax.random.normal(key[0], shape, jnp.float64)
    t = jax.random.normal(key[1], shape, jnp.float64)
    want = np.stack([_pad_axis_by_axis(np.asarray(m), rules) for m in x])
    lin = _pad_axis_by_axis(np.asarray(t[0]), rules, linear=True)
    periodic = tuple(r[0] for r in rules)
    scale = tuple((1.0, 1.0) if r[0] else (r[1][0], r[2][0]) for r in rules)
    chain = jax.jit(lambda v: grid_module._pad_ghosts_chain(v, periodic, scale))(t[0])
    np.testing.assert_allclose(chain, lin, rtol=1e-15)
    pad = lambda v: pad_ghosts(v, rules)
    np.testing.assert_allclose(jax.jit(jax.vmap(pad))(x), want, rtol=1e-15, atol=1e-15)
    # a leading axis the rules leave alone, and a batch on an inner axis
    np.testing.assert_allclose(jax.jit(pad)(x), want, rtol=1e-15)
    inner = jax.vmap(pad, in_axes=1, out_axes=1)(jnp.stack([x, 2 * x], axis=1))
    np.testing.assert_allclose(inner[:, 1], pad(2 * x), rtol=1e-15)
    np.testing.assert_allclose(jax.jit(pad)(x.astype(jnp.float32)), want, rtol=2e-7, atol=2e-7)
    value, tangent = jax.jvp(pad, (x[0],), (t[0],))
    np.testing.assert_allclose(value, want[0], rtol=1e-15)
    np.testing.assert_allclose(tangent, lin, rtol=1e-15)
    ct = jax.random.normal(key[2], (3, *want.shape[1:]), jnp.float64)
    back = jax.vmap(lambda c: jax.vjp(pad, x[0])[1](c)[0])(ct)
    for c, b in zip(np.asarray(ct), np.asarray(back)):
        np.testing.assert_allclose(np.sum(lin * c), np.sum(np.asarray(t[0]) * b), rtol=1e-13)
    nan = jax.jit(pad)(jnp.full(shape[1:], jnp.nan))
    zero_ends = _pad_axis_by_axis(np.ones(shape[1:]), rules, linear=True) == 0
    assert zero_ends.any() == any(0.0 in (r[1][0], r[2][0]) for r in rules if not r[0])
    constant = _pad_axis_by_axis(np.zeros(shape[1:]), rules)  # what is left of a ghost of scale 0
    np.testing.assert_allclose(np.asarray(nan)[zero_ends], constant[zero_ends], rtol=1e-15)


def test_materialise_is_the_identity_in_value_and_derivative():
    """``grid.materialise`` returns its pytree bit for bit (also with a NaN first entry, where its
    loop runs twice, and with integer, boolean and empty leaves), under jit and vmap, keeps its loop
    in the compiled program, and passes tangents and cotangents through unchanged."""
    x = jnp.linspace(-1.0, 2.0, 24).reshape(4, 6)
    tree = {"a": x, "b": (x[0] * 3.0, jnp.arange(5), x > 0, jnp.zeros((0, 3)))}
    out = jax.jit(materialise)(tree)
    assert jax.tree.structure(out) == jax.tree.structure(tree)
    for got, want in zip(jax.tree.leaves(out), jax.tree.leaves(tree)):
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
    assert jax.jit(materialise)({}) == {}
    assert " while(" in jax.jit(materialise).lower(x).compile().as_text()  # not folded away
    bad = x.at[0, 0].set(jnp.nan)
    np.testing.assert_array_equal(jax.jit(materialise)(bad), bad)  # NaN == NaN for this check
    np.testing.assert_array_equal(jax.vmap(materialise)(bad), bad)
    f = lambda y: jnp.sum(jnp.sin(materialise(y * y)))
    np.testing.assert_allclose(jax.grad(f)(x), 2.0 * x * jnp.cos(x * x), rtol=1e-12)
    t = jnp.cos(x)
    primal, tangent = jax.jvp(materialise, (x,), (t,))
    np.testing.assert_array_equal(primal, x)
    np.testing.assert_array_equal(tangent, t)


def test_cotangent_buffer_is_the_identity_and_buffers_only_the_cotangent():
    """``grid.cotangent_buffer`` passes values, tangents (also batched, as ``jax.jacfwd`` runs them)
    and cotangents through unchanged; only reverse mode's compiled program gains the buffer's loop."""
    x = jnp.linspace(-1.0, 2.0, 24).reshape(4, 6)
    f = lambda y: jnp.sum(jnp.sin(cotangent_buffer(y * y)))
    np.testing.assert_array_equal(jax.jit(cotangent_buffer)(x), x)
    np.testing.assert_allclose(jax.grad(f)(x), 2.0 * x * jnp.cos(x * x), rtol=1e-12)
    np.testing.assert_allclose(
        jax.jacfwd(lambda y: cotangent_buffer(y * y))(x[0]), np.diag(2.0 * x[0]), rtol=1e-12
    )
    np.testing.assert_allclose(
        jax.vmap(jax.grad(f))(x[:, None]), (2.0 * x * jnp.cos(x * x))[:, None], rtol=1e-12
    )
    if jax.default_backend() == "cpu":  # materialise adds its loop on the CPU only
        assert " while(" not in jax.jit(f).lower(x).compile().as_text()
        assert " while(" not in jax.jit(lambda y, t: jax.jvp(f, (y,), (t,))).lower(x, x).compile().as_text()
        assert " while(" in jax.jit(jax.grad(f)).lower(x).compile().as_text()


def test_one_solid_takes_its_velocity_everywhere_as_the_nearest_solid_rule_gives():
    """With a single moving obstacle every face takes its velocity without face distances; the
    rule for several solids (the nearest one's velocity) gives the same field for two copies."""
    g = je.Grid((12, 10), 1.0 / 12)
    ob = je.Obstacle("sphere", centre=(0.45, 0.5), size=(0.2,), velocity=(0.3, -0.1), angular_velocity=2.0)
    one = je._world.obstacle_fields(je.Config(g, obstacles=(ob,)), 0.1, jnp.float64)
    two = je._world.obstacle_fields(je.Config(g, obstacles=(ob, ob)), 0.1, jnp.float64)
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(two)):
        np.testing.assert_array_equal(a, b)
    assert float(jnp.max(jnp.abs(one[1][0]))) > 0.1  # the velocities are not all zero


def test_projection_with_kept_buffers_equals_the_plain_one():
    """A moving obstacle's projection (``keep_buffers=True``, which ``step`` picks for solids that
    move or change) gives the plain projection's velocity and pressure, and its gradient."""
    g = je.Grid((16, 16), 1.0 / 16)
    ob = je.Obstacle("sphere", centre=(0.45, 0.5), size=(0.2,), velocity=(0.3, 0.0))
    cfg = je.Config(g, boundaries=je.closed_box(2), obstacles=(ob,))
    phi, u_solid = je._world.obstacle_fields(cfg, 0.1, jnp.float64)
    fr = fluid_fractions(g, cfg.boundaries, phi, jnp.float64)
    u = tuple(jnp.sin(3.0 * jnp.arange(272.0).reshape(s)) for s in ((17, 16), (16, 17)))
    u = fix_normal_velocity(u, g, cfg.boundaries)
    q0 = jnp.zeros(g.shape)

    def run(keep, scale):
        frs = tuple(f * scale for f in fr)
        return project(u, g, cfg.boundaries, frs, u_solid, q0, cfg.pressure, keep_buffers=keep)

    (u1, q1, s1), (u0, q0_, s0) = run(True, 1.0), run(False, 1.0)
    assert int(s1["num_steps"]) == int(s0["num_steps"]) > 0
    for a, b in zip((*u1, q1), (*u0, q0_)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(b))))
    loss = lambda keep: jax.grad(lambda c: jnp.sum(run(keep, c)[0][0] ** 2))(1.0)
    np.testing.assert_allclose(loss(True), loss(False), rtol=1e-10)
    # The buffers are kept: one loop for each level's coefficients (the finest shared by PCG's
    # operator and the V-cycle), and none without keep_buffers.
    loops = lambda keep: jax.jit(lambda c: run(keep, c)).lower(1.0).compile().as_text().count(" while(")
    levels = len(je._fluid.multigrid.levels(g))
    assert loops(True) - loops(False) == levels


def test_linear_sampling_is_exact_for_linear_fields_and_cubic_for_cubics_in_the_interior():
    g = je.Grid((16, 12), (0.1, 0.2), origin=(-0.5, 0.3))
    bcs = je.closed_box(2)
    x = g.cell_centres()
    lin = 2.0 * x[..., 0] - 3.0 * x[..., 1] + 1.0
    pts = jnp.array([[0.1, 1.1], [0.73, 2.0], [-0.3, 0.7]])
    exact = 2.0 * pts[:, 0] - 3.0 * pts[:, 1] + 1.0
    np.testing.assert_allclose(sample(g, pad_cells(lin, g, bcs), g.offsets(None), pts), exact, atol=1e-12)
    cub = x[..., 0] ** 3 - x[..., 1] ** 2
    got = sample(g, pad_cells(cub, g, bcs), g.offsets(None), pts, order=3)
    # Catmull-Rom reproduces quadratics exactly; the clamp may act only at extrema
    ref = pts[:, 0] ** 3 - pts[:, 1] ** 2
    np.testing.assert_allclose(got, ref, atol=2e-3)


def test_stencils_second_order():
    errs = []
    for n in (16, 32, 64):
        g = je.Grid((n, n), 1.0 / n, periodic=(True, True))
        bcs = je.periodic_box(2)
        x = g.cell_centres()
        f = jnp.sin(2 * jnp.pi * x[..., 0]) * jnp.cos(2 * jnp.pi * x[..., 1])
        lap = laplacian(pad_cells(f, g, bcs), g.spacing)
        errs.append(float(jnp.max(jnp.abs(lap + 8 * jnp.pi**2 * f))))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 1.9), orders


def test_divergence_of_rigid_rotation_vanishes_and_layout_average_is_exact_for_linear_fields():
    g = je.Grid((12, 10, 8), 0.1)
    omega = jnp.array([0.3, -1.0, 2.0])
    u = tuple(jnp.cross(omega, g.face_centres(a) - 0.5)[..., a] for a in range(3))
    assert float(jnp.max(jnp.abs(divergence(u, g.spacing, g.periodic)))) < 1e-12
    slip = tuple((je.Side(slip=True), je.Side(slip=True)) for _ in range(3))
    for axis in (None, 0, 1, 2):
        vel = velocity_on_layout(u, g, slip, axis)
        x = g.cell_centres() if axis is None else g.face_centres(axis)
        exact = jnp.cross(omega, x - 0.5)
        for b in range(3):
            inner = tuple(slice(1, -1) for _ in range(3))  # ghosts copy at the walls
            np.testing.assert_allclose(vel[b][inner], exact[..., b][inner], atol=1e-12)


def test_no_slip_ghost_puts_the_wall_velocity_on_the_wall():
    g = je.Grid((6, 6), 1.0 / 6)
    lid = ((je.Side(), je.Side()), (je.Side(), je.Side(velocity=(2.0, 0.0))))
    u = jnp.ones(g.face_shape(0)) * 0.5
    up = pad_face(u, 0, g, lid)
    np.testing.assert_allclose(0.5 * (up[:, -1] + up[:, -2]), 2.0)  # mean across the top wall
    np.testing.assert_allclose(0.5 * (up[:, 0] + up[:, 1]), 0.0)  # still bottom wall


def test_rollout_equals_repeated_steps_and_observes_every_step():
    g = je.Grid((12, 12), 1.0 / 12)
    cfg = je.Config(
        g,
        scalars=(je.ScalarField("smoke"),),
        buoyancy_density="smoke",
        obstacles=(je.Obstacle("box", (0.5, 0.6), (0.1, 0.05)),),
    )
    x = g.cell_centres()
    params = je.make_params(cfg, gravity=[0.0, -1.0], buoyancy_density=-1.0, kappa={"smoke": 1e-3})
    state = je.make_state(cfg, scalars={"smoke": jnp.exp(-jnp.sum((x - 0.3) ** 2, -1) / 0.01)}, dt=0.02)
    step = je.make_step(cfg)
    ref = state
    for _ in range(7):
        ref = step(ref, params)
    out, obs = jax.jit(
        lambda s: je.rollout(s, params, cfg, 7, chunk=3, observe=lambda s: s.t, checkpoint="chunk")
    )(state)
    np.testing.assert_allclose(out.scalars["smoke"], ref.scalars["smoke"], atol=1e-12)
    np.testing.assert_allclose(out.u[1], ref.u[1], atol=1e-12)
    np.testing.assert_allclose(obs, 0.02 * np.arange(1, 8), atol=1e-12)
    assert int(out.step) == 7 and int(out.pressure_iterations) > 0
    assert float(out.pressure_residual) <= cfg.pressure.rtol
    assert np.all(np.asarray(out.nan_step) == -1)
    kept_rollout = jax.jit(lambda s: je.rollout(s, params, cfg, 7, observe=lambda s: s.t, checkpoint="none"))
    kept, obs = kept_rollout(state)
    np.testing.assert_allclose(kept.scalars["smoke"], ref.scalars["smoke"], atol=1e-12)
    np.testing.assert_allclose(obs, 0.02 * np.arange(1, 8), atol=1e-12)
    # No steps: the state back and an empty stack of observations, in every mode.
    for mode in ("chunk", "none"):
        same, none_seen = je.rollout(state, params, cfg, 0, observe=lambda s: s.t, checkpoint=mode)
        assert none_seen.shape == (0,) and float(same.t) == float(state.t)


def _remat_count(f, *args) -> int:
    """How many checkpoints (``remat``) the jaxpr of ``f`` holds, nested ones included."""

    def count(jaxpr):
        n = 0
        for eqn in jaxpr.eqns:
            n += eqn.primitive.name.startswith("remat") or eqn.primitive.name == "checkpoint"
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                n += count(sub)
        return n

    return count(jax.make_jaxpr(f)(*args).jaxpr)


def test_rollout_checkpoint_modes_recompute_what_they_say():
    """``"none"`` adds no checkpoint to those inside a step; ``"chunk"`` adds the chunks' and
    ``"step"`` one around every step as well (``"auto"``, which keeps four 8x8 steps, counts as
    ``"none"``). Counted in the rollouts' jaxprs (a scan's body is the step's own jaxpr). Then the
    three modes' float64 gradients agree to roundoff (each mode's gradient also meets central
    differences: "step" in test_erosion, "chunk" in test_sediment, "none" in test_acid). A
    Jacobi-preconditioned solve and semi-Lagrangian advection keep the three compilations small:
    the modes differ only in what the rollout recomputes, not in the step."""
    g = je.Grid((8, 8), 1.0 / 8)
    cfg = je.Config(
        g,
        scalars=(je.ScalarField("smoke"),),
        buoyancy_density="smoke",
        pressure=je.PressureConfig(preconditioner="jacobi"),
        advection="semi_lagrangian",
    )
    params = je.make_params(cfg, gravity=[0.0, -1.0], buoyancy_density=-1.0)
    state = je.make_state(cfg, scalars={"smoke": jnp.ones(g.shape)}, dt=0.02)
    one = _remat_count(lambda s: je.step(s, params, cfg), state)
    counts = {
        mode: _remat_count(lambda s, mode=mode: je.rollout(s, params, cfg, 4, 2, checkpoint=mode), state)
        for mode in ("none", "chunk", "step", "auto")
    }
    assert one > 0  # the interpolation's own checkpoint
    # four steps of an 8x8 grid fit the budget: "auto" keeps them all
    assert counts == {"none": one, "chunk": one + 1, "step": one + 2, "auto": one}, (counts, one)

    # Whatever is recomputed, the gradient is the same (float64, to roundoff).
    def loss(p, mode):
        out = je.rollout(state, p, cfg, 4, 2, checkpoint=mode)
        return jnp.sum(out.scalars["smoke"] * g.cell_centres()[..., 1])

    grads = {m: jax.jit(jax.grad(loss), static_argnums=1)(params, m) for m in ("none", "chunk", "step")}
    assert abs(float(grads["chunk"].buoyancy_density)) > 0
    for mode in ("none", "step"):
        for a, b in zip(jax.tree.leaves(grads[mode]), jax.tree.leaves(grads["chunk"])):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)


def test_nan_step_names_the_first_bad_step():
    g = je.Grid((8, 8), 1.0 / 8)
    cfg = je.Config(g, scalars=(je.ScalarField("dye", diffuse=False),))
    dye = jnp.zeros(g.shape).at[3, 3].set(jnp.nan)
    state = je.make_state(cfg, scalars={"dye": dye}, dt=0.01)
    out = je.rollout(state, je.make_params(cfg), cfg, 3)
    names = je._world.field_names(cfg)
    assert int(out.nan_step[names.index("dye")]) == 0
    assert int(out.nan_step[names.index("velocity")]) == -1


def test_config_rejects_bad_values_with_the_field_name():
    g = je.Grid((8, 8), 0.1)
    with pytest.raises(ValueError, match="cfl"):
        je.Config(g, cfl=1.5)
    with pytest.raises(ValueError, match="advection"):
        je.Config(g, advection="upwind")
    with pytest.raises(ValueError, match="spacing"):
        je.Grid((8, 8), -0.1)
    with pytest.raises(ValueError, match="periodic"):
        je.Config(g, boundaries=((je.Side("periodic"), je.Side()), (je.Side(), je.Side())))
    with pytest.raises(ValueError, match="tangential"):
        je.Config(g, boundaries=((je.Side(), je.Side(velocity=(1.0, 0.0))), (je.Side(), je.Side())))
    with pytest.raises(ValueError, match="buoyancy_density"):
        je.Config(g, buoyancy_density="smoke")


def _public_callables():
    import jaxerode._boundary
    import jaxerode._diffusion
    import jaxerode._fluid.advect
    import jaxerode._fluid.multigrid
    import jaxerode._fluid.pcg
    import jaxerode._fluid.pressure
    import jaxerode._grid
    import jaxerode.bodies
    import jaxerode._density
    import jaxerode._frame
    import jaxerode.levelset
    import jaxerode.meshes
    import jaxerode._phenomena.erosion
    import jaxerode._phenomena.sediment
    import jaxerode._shapes
    import jaxerode._world

    modules = [
        je,
        jaxerode._boundary,
        jaxerode._diffusion,
        jaxerode._fluid.advect,
        jaxerode._fluid.multigrid,
        jaxerode._fluid.pcg,
        jaxerode._fluid.pressure,
        jaxerode._grid,
        jaxerode._shapes,
        jaxerode._world,
        jaxerode._frame,
        jaxerode.levelset,
        jaxerode.bodies,
        jaxerode.meshes,
        jaxerode._density,
        jaxerode._phenomena.erosion,
        jaxerode._phenomena.sediment,
        je.scene,
        je.simulate,
    ]
    seen = {}
    for mod in modules:
        for name, obj in vars(mod).items():
            if name.startswith("_") or not (inspect.isfunction(obj) or inspect.isclass(obj)):
                continue
            # objects defined under their own name (not parsers built by a factory)
            if getattr(obj, "__module__", "").startswith("jaxerode") and obj.__name__ == name:
                seen[f"{obj.__module__}.{name}"] = obj
    return seen


def test_every_public_function_and_class_has_a_docstring():
    missing = [name for name, obj in _public_callables().items() if not (obj.__doc__ or "").strip()]
    assert not missing, missing


def test_auto_checkpoint_keeps_what_fits_and_bounds_a_steps_intermediates():
    """``checkpoint="auto"`` takes "none" while all steps' intermediates fit the budget, then
    "chunk" while a chunk's do, then "step"; ``step_bytes`` is above what reverse mode keeps for
    one step (the step's VJP residuals, counted by ``jax.eval_shape``), here for smoke around an
    obstacle, for eight fields with viscosity and MacCormack advection, and for the fitting
    flume's eroding body."""
    import equinox as eqx
    from fitting import scenes

    from jaxerode import _world as world

    assert world.auto_checkpoint(10, 5, 2, budget=50) == "none"
    assert world.auto_checkpoint(10, 6, 2, budget=50) == "chunk"
    assert world.auto_checkpoint(10, 6, 6, budget=50) == "step"
    assert world.auto_checkpoint(60, 6, 1, budget=50) == "chunk"  # a step a chunk: never "step"
    g = je.Grid((16, 16), 1.0 / 16)
    cfg = je.Config(
        g,
        scalars=(je.ScalarField("smoke"),),
        buoyancy_density="smoke",
        obstacles=(je.Obstacle("sphere", centre=(0.5, 0.4), size=(0.15,)),),
        pressure=je.PressureConfig(preconditioner="jacobi"),
    )
    params = je.make_params(cfg, gravity=[0.0, -1.0], buoyancy_density=-1.0)
    state = je.make_state(cfg, scalars={"smoke": jnp.ones(g.shape)}, dt=0.02)
    names = [f"f{i}" for i in range(8)]
    many = je.Config(
        g,
        scalars=tuple(je.ScalarField(n) for n in names),
        buoyancy_density="f0",
        viscosity=True,
        advection="maccormack",
        pressure=je.PressureConfig(preconditioner="jacobi"),
    )
    many_params = je.make_params(many, gravity=[0.0, -1.0], buoyancy_density=-1.0, viscosity=1e-3)
    many_state = je.make_state(many, scalars={n: jnp.ones(g.shape) for n in names}, dt=0.02)
    flume = scenes.parse(scenes.flume(steps=20))
    setups = (
        (cfg, state, params),
        (many, many_state, many_params),
        (flume.config, flume.state, flume.params),
    )
    for c, s, p in setups:
        vjp = jax.eval_shape(lambda s, p, c=c: jax.vjp(lambda s, p: je.step(s, p, c), s, p)[1], s, p)
        kept = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(vjp))
        assert 0 < kept <= world.step_bytes(c, s), (kept, world.step_bytes(c, s))
    per = world.step_bytes(cfg, state)
    single = eqx.tree_at(lambda s: s.pressure, state, state.pressure.astype(jnp.float32))
    assert world.step_bytes(cfg, single) == per // 2
    assert world.checkpoint_plan(cfg, state, 7) == ("none", 2)
    n = world.AUTO_BYTES // per + 1  # one step past the budget
    assert world.checkpoint_plan(cfg, state, n) == ("chunk", int(math.sqrt(n)))
    with pytest.raises(ValueError, match="checkpoint must be 'auto', 'chunk', 'step' or 'none', got 'all'"):
        world.checkpoint_plan(cfg, state, 7, checkpoint="all")
