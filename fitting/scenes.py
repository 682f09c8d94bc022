"""Small scenes for fitting (as scene dicts, parsed by ``jaxerode.scene.parse_scene``): the
examples, tests and the benchmark share them so that each is compiled once per process.

Each is sized for a 2-core CPU: a fluid grid of a few hundred cells and tens of steps, with the
constant to be fitted moving the surface by one to a few body cells.
"""

from __future__ import annotations

import copy
import math

from jaxerode import scene as sc


def flume(steps: int = 20, k: float = 0.02, tau_c: float = 1.5, dt: float = 0.01, scale: int = 1) -> dict:
    """2D: a channel flow (inflow 1 m/s) over a block that erodes (paper 5.1). SI units.

    ``scale`` refines both grids by that factor (fluid 32x16 cells, body 24x20 cells of 1/64 m at
    1); the shear is sampled 1/32 m off the surface at every scale (``erosion.distance_m``), so a
    finer scene has the same physics. ``steps`` and ``dt`` are the caller's (scale them too)."""
    return {
        "scene": {"name": "fit_flume", "description": "a block eroding in a channel flow"},
        "grid": {"shape": [32 * scale, 16 * scale], "size": [1.0, 0.5]},
        "time": {"frames": 1, "frame_dt": dt * steps, "dt": dt},
        "fluid": {"pressure_predictor": False},
        "erosion": {"distance_m": 1 / 32},
        "boundaries": {
            "x_lower": {"kind": "inflow", "speed": 1.0},
            "x_upper": "open",
            "y_upper": {"kind": "wall", "slip": True},
        },
        "bodies": [
            {
                "name": "block",
                "cells": [24 * scale, 20 * scale],
                "spacing": 1 / (64 * scale),
                "position": [0.4, 0.1],
                "shape": {"type": "box", "half_size": [0.1, 0.07]},
                "erosion": {"k": k, "tau_c": tau_c, "K": 1.0, "m": 0.5},
            }
        ],
    }


def flume3d(steps: int, n: int = 64, dt: float = 0.005) -> dict:
    """3D: the flume of ``flume`` in a 1 m cube of ``n^3`` fluid cells (inflow 1 m/s along x), with
    an eroding box of 24 x 20 x 24 body cells (1/64 m) on the floor. The benchmarks' large case."""
    raw = flume(steps=steps, dt=dt)
    raw["scene"] = {"name": "fit_flume3d", "description": "a block eroding in a 3D channel flow"}
    raw["grid"] = {"shape": [n, n, n], "size": [1.0, 1.0, 1.0]}
    raw.pop("erosion")  # l is one fluid cell, as in the benchmarks' recorded figures
    for side in ("z_lower", "z_upper"):
        raw["boundaries"][side] = {"kind": "wall", "slip": True}
    body = raw["bodies"][0]
    body.update(cells=[24, 20, 24], position=[0.4, 0.1, 0.5])
    body["shape"] = {"type": "box", "half_size": [0.1, 0.07, 0.1]}
    return raw


def bath(temperature: float = 330.0, steps: int = 20, A: float = 60.0, B: float = 2000.0, heat=None) -> dict:
    """2D: a metal slab under a still acid bath at a fixed temperature (paper 5.3); with ``heat``
    a temperature field that the reaction heats instead."""
    fields = [
        {"name": "acid", "kappa": 20.0, "initial": 1.0},
        {"name": "gas", "diffuse": False},
    ]
    acid = {"temperature": temperature}
    if heat is not None:
        fields.append({"name": "temperature", "kappa": 1e-3, "initial": temperature})
        acid = {"reaction": {"temperature": "temperature"}, "heat": heat, "heat_capacity": 1.0}
    return {
        "scene": {"name": "fit_bath", "description": "a metal slab corroding in an acid bath"},
        "grid": {"shape": [16, 32], "size": [0.25, 0.5]},
        "time": {"frames": 1, "frame_dt": 0.02 * steps, "dt": 0.02},
        "fluid": {"gravity": [0.0, 0.0]},
        "fields": fields,
        "acid": acid,
        "bodies": [
            {
                "name": "metal",
                "cells": [16, 16],
                "spacing": 1 / 64,
                "position": [0.125, 0.0],
                "origin": [-0.125, 0.0],
                "shape": {"type": "plane", "centre": [0.0, 0.15], "normal": [0.0, 1.0]},
                "density": 4.5,
                "acid": {"A": A, "B": B, "molar_mass": 1.0},
            }
        ],
    }


def bath3d(
    temperature: float = 330.0, steps: int = 10, A: float = 60.0, B: float = 2000.0, n: int = 8
) -> dict:
    """3D: a round tablet (a cylinder, radius 0.06 m, half height 0.03 m) corroding in a still
    acid bath at a fixed temperature (paper 5.3, Figure 1), in a 0.25 m cube of ``n^3`` fluid
    cells, its level set on 24^3 cells of 1/128 m."""
    raw = bath(temperature, steps, A, B)
    raw["scene"] = {"name": "fit_bath3d", "description": "a tablet corroding in a 3D acid bath"}
    raw["grid"] = {"shape": [n, n, n], "size": [0.25, 0.25, 0.25]}
    raw["fluid"] = {"gravity": [0.0, 0.0, 0.0]}
    body = raw["bodies"][0]
    body.update(cells=[24, 24, 24], spacing=1 / 128, position=[0.125, 0.125, 0.125], origin=[-0.09375] * 3)
    body["shape"] = {"type": "cylinder", "radius": 0.06, "half_height": 0.03}
    return raw


def tank(steps: int = 30, radius: float = 1.0e-4, hindered: str = "paper") -> dict:
    """2D: suspended sand in still water settles onto a ground bed that grows (paper 5.2)."""
    return {
        "scene": {"name": "fit_tank", "description": "sand settling onto a bed"},
        "grid": {"shape": [16, 32], "size": [0.1, 0.2]},
        "time": {"frames": 1, "frame_dt": 0.05 * steps, "dt": 0.05},
        "fluid": {"gravity": [0.0, -9.81]},
        "fields": [
            {
                "name": "sediment",
                "diffuse": False,
                "initial": [
                    {"shape": "box", "centre": [0.05, 0.09], "half_size": [0.06, 0.05], "value": 200.0}
                ],
            }
        ],
        "sediment": {
            "radius": radius,
            "particle_density": 2650.0,
            "fluid_density": 1000.0,
            "viscosity": 1e-3,
            "hindered": hindered,
            "distance": 0.5,
        },
        "bodies": [
            {
                "name": "bed",
                "cells": [16, 16],
                "spacing": 0.1 / 16,
                "position": [0.05, 0.0],
                "origin": [-0.05, -0.02],
                "density": 1600.0,
                "ground": True,
                "shape": {"type": "plane", "centre": [0.0, 0.02], "normal": [0.0, 1.0]},
            }
        ],
    }


def tank_target_time(radius: float, steps: int = 30, dt: float = 0.05) -> float:
    """When to look at the bed of ``tank`` for sand of ``radius`` (m): once the sand has fallen
    0.06 m (half its cloud's height) at its Stokes speed ``(2/9) r^2 (rho_s - rho_f) g / mu``,
    rounded up to a step ``dt`` (s), at most the scene's end ``steps * dt``. Later, every grain
    of a coarse sand has landed and the bed no longer depends on the radius (at 2.5e-4 m the
    speed is 0.22 m/s: all of it is down within about 0.5 s)."""
    speed = 2.0 / 9.0 * radius**2 * (2650.0 - 1000.0) * 9.81 / 1e-3
    return min(steps * dt, round(dt * math.ceil(0.06 / speed / dt - 1e-9), 9))


def parse(scene: dict, **edits) -> sc.Scene:
    """``scene`` parsed, after setting dotted ``edits`` (``{"time.dt": 0.02}``)."""
    raw = copy.deepcopy(scene)
    for path, value in edits.items():
        node = raw
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node.setdefault(k, {})
        node[keys[-1]] = value
    return sc.parse_scene(raw)
