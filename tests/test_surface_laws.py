"""A surface law defined in one file: ``Polish`` wears every body surface away at a constant rate
and puts what it removes into a field ``dust``. Registered once, it runs through a scene file,
the stability bound, the step, the summary and a fit of its constant; and the built-in laws are
instances of the same protocol (docs/surface-laws.md shows this law as the worked example)."""

import dataclasses
import json
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting import solve
from fitting.problem import Problem
from fitting.targets import Target
import jaxerode as je
from jaxerode import bodies as solid
from jaxerode import laws, simulate, timestep
from jaxerode import scene as sc
from jaxerode._phenomena import acid as acid_law
from jaxerode._phenomena import erosion as erosion_law
from jaxerode._phenomena import sediment as sediment_law


@laws.register
@dataclasses.dataclass(frozen=True)
class Polish(laws.SurfaceLaw):
    """Wears each surface away at ``rate`` (length/time, per body); the mass removed goes into the
    field ``dust`` (mass/length^d), spread evenly over the domain."""

    name: ClassVar[str] = "polish"
    constants: ClassVar[dict] = {
        "rate": laws.Constant(low=0.0, unit="length/time", transform="log", fit_range=(1e-6, 1.0)),
    }

    def normal_speed(self, s):
        rate = s.params.laws["polish"]["rate"]
        return -jnp.broadcast_to(rate.reshape((-1,) + (1,) * s.bodies.ndim), s.bodies.phi.shape)

    def exchange(self, before, s):
        d = before.ndim
        cell = jnp.prod(before.spacing, axis=1) * before.frame.scale**d
        h_old = jax.vmap(solid.inside_fraction)(before.phi, before.spacing)
        h_new = jax.vmap(solid.inside_fraction)(s.bodies.phi, s.bodies.spacing)
        lost = jnp.sum((before.density * h_old - s.bodies.density * h_new) * cell.reshape((-1,) + (1,) * d))
        g = s.config.grid
        volume = math.prod(g.shape) * g.cell_volume
        return s.replace(scalars={**s.scalars, "dust": s.scalars["dust"] + lost / volume})

    def record(self, host, scene, bodies):
        vol = scene.config.grid.cell_volume
        return {"polish": {"dust_mass": float(np.sum(host.scalars["dust"], dtype=np.float64) * vol)}}


SCENE = """
[scene]
name = "polished"

[grid]
shape = [16, 16]
size = [1.0, 1.0]

[time]
frames = 3
frame_dt = 0.1

[[fields]]
name = "dust"
diffuse = false
advect = false

[[bodies]]
name = "disc"
cells = [24, 24]
spacing = 0.025
position = [0.5, 0.5]
density = 2000.0

[bodies.shape]
type = "sphere"
radius = 0.2

[bodies.polish]
rate = {rate}

[output]
preview = "dust"
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("polish")
    path = folder / "polished.toml"
    path.write_text(SCENE.replace("{rate}", "0.3"))
    scene = sc.load_scene(str(path))
    summary = simulate.run(scene, folder / "out", progress=False)
    return scene, summary, folder


def test_the_scene_file_turns_the_law_on_with_its_constants(run):
    scene, _, _ = run
    assert [type(law) for law in laws.surface_laws(scene.config)] == [laws.SetSpeed, Polish]
    np.testing.assert_allclose(np.asarray(scene.params.laws["polish"]["rate"]), [0.3])
    assert scene.bodies[0].laws == ("polish",)


def test_a_bad_constant_is_one_line_naming_its_key(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(SCENE.replace("{rate}", "-1.0"))
    with pytest.raises(sc.SceneError, match=r"bad\.toml: bodies\[0\]\.polish\.rate = -1\.0: must be >= 0"):
        sc.load_scene(str(path))
    path.write_text(SCENE.replace("rate = {rate}", "rat = 0.1"))
    with pytest.raises(sc.SceneError, match=r"did you mean .*rate"):
        sc.load_scene(str(path))


def test_the_stability_bound_counts_the_law(run):
    """0.3 m/s over 2.5 cm body cells: a level-set rate of 0.3 * 2 / 0.025 = 24 per second, so a
    0.1 s frame needs ceil(0.1 * 24 / (solids.cfl 0.5 * max_substeps 4)) = 2 steps, though the
    fluid is at rest."""
    scene, summary, _ = run
    assert timestep.levelset_rates(scene.config, scene.params, scene.state)[0] == pytest.approx(24.0)
    assert timestep.substeps(scene, 0.0) == 2
    assert [r["substeps"] for r in summary["per_frame"][1:]] == [2, 2, 2]


def test_the_step_moves_the_surface_and_the_exchange_keeps_the_mass(run):
    scene, summary, _ = run
    per = summary["per_frame"]
    lost = per[0]["bodies"]["disc"]["mass"] - per[-1]["bodies"]["disc"]["mass"]
    # the disc's radius shrinks by rate * t = 0.09 m: its area from pi 0.2^2 to pi 0.11^2
    area = per[-1]["bodies"]["disc"]["volume"]
    assert area == pytest.approx(math.pi * 0.11**2, rel=0.03)
    # the summary's record of the law (its own entry): the dust holds what the disc lost
    assert per[-1]["polish"]["dust_mass"] == pytest.approx(lost, rel=1e-6)
    assert per[0]["polish"]["dust_mass"] == 0.0


def test_a_fit_recovers_the_laws_constant_from_a_frame_file(run):
    """The run's frame 2 (t = 0.2 s) as the target, the fit started 3x off: bodies.disc.polish.rate
    (and its shorthand) is a free parameter like the built-in laws' constants."""
    scene, _, folder = run
    target = Target.from_file(
        folder / "out" / "frames" / "frame_00002.npz", None, scene.state.bodies, 0, body="disc"
    )
    problem = Problem(scene, {"bodies.disc.polish.rate": 0.9}, [target])
    result = solve.fit(problem, "levenberg_marquardt", max_steps=20)
    assert result.converged, result.reason
    assert result.values["bodies.disc.polish.rate"] == pytest.approx(0.3, rel=1e-3)
    from fitting.free import available, default_range

    assert "polish.rate" in available(scene) and default_range("polish.rate") == (1e-6, 1.0)


def test_the_built_in_laws_are_one_list_in_the_steps_order():
    """A Config with every built-in law and the registered one: the acid's split step first, then
    the summed laws; deposition without ground bodies moves nothing (it only exchanges)."""
    g = je.Grid((8, 8), 1.0 / 8)
    fields = (je.ScalarField("sediment"), je.ScalarField("acid"), je.ScalarField("dust"))
    reaction = acid_law.Reaction(products=(), temperature=None)
    config = je.Config(
        g,
        scalars=fields,
        bodies=je.BodySettings(capacity=1, shape=(8, 8)),
        erosion=erosion_law.ErosionConfig(),
        sediment=sediment_law.SedimentConfig(field="sediment"),
        acid=acid_law.AcidConfig(reaction=reaction),
        laws=(Polish(),),
    )
    listed = laws.surface_laws(config)
    assert [type(law) for law in listed] == [laws.Acid, laws.SetSpeed, laws.Erosion, laws.Deposition, Polish]
    assert [law.split for law in listed] == [True, False, False, False, False]
    assert [law.moves() for law in listed] == [True, True, True, False, True]
    with pytest.raises(ValueError, match="exists already"):
        laws.register(type("Erosion2", (laws.SurfaceLaw,), {"name": "erosion"}))


def test_the_summary_file_has_the_laws_entry(run):
    _, _, folder = run
    s = json.loads((folder / "out" / "summary.json").read_text())
    assert s["per_frame"][-1]["polish"]["dust_mass"] > 0
