"""``jaxerode fit``: fit a scene's constants to target shapes (a plug-in command of ``jaxerode``,
registered through the ``jaxerode.commands`` entry point, so the core never imports fitting).

    jaxerode fit SCENE --target FILE[@TIME] [--target ...] --free erosion.k,erosion.tau_c
                 --out DIR [--start erosion.k=0.01,...] [--body NAME] [--camera SPEC]
                 [--pixels ROWS,COLS] [--residual sdf|occupancy|surface] [--solver NAME]
                 [--mode fwd|bwd] [--max-steps N] [--quiet]

A target is a mesh (.obj, .stl, .ply, .glb, .off), a signed-distance or occupancy array (.npy,
.npz) on the body grid, or a silhouette (.png) seen by ``--camera``: ``ortho`` (2D scenes: the
plane itself), ``ortho:AXIS`` (3D: along x, y or z over the body's box), or
``persp:PX,PY,PZ:LX,LY,LZ:FOV`` (position, look-at, vertical field of view in degrees). TIME is in
seconds (default: the scene's end, ``time.frames * time.frame_dt``). Writes DIR/fitted.toml (the
scene with the fitted values), DIR/report.json, DIR/loss.png, DIR/compare_<i>.png (target red,
fit green, overlap yellow) and the fitted shape (DIR/fitted_<body>.obj or .svg).
"""

from __future__ import annotations

import os
import sys

import numpy as np

NAME = "fit"
AXES = "xyz"


def register(sub) -> None:
    """Add the ``fit`` command to the ``jaxerode`` argument parser's subparsers."""
    f = sub.add_parser(NAME, help="fit a scene's constants to target shapes (optimistix)")
    f.add_argument("scene", metavar="SCENE", help="a .toml scene file or a built-in scene name")
    f.add_argument("--target", action="append", required=True, metavar="FILE[@TIME]", help="a target shape")
    f.add_argument("--free", required=True, metavar="NAMES", help="comma-separated free parameters")
    f.add_argument("--out", required=True, metavar="DIR", help="output folder")
    f.add_argument("--start", default="", metavar="NAME=VALUE,...", help="start values (physical units)")
    f.add_argument("--body", metavar="NAME", help="the body the targets show (default: the first)")
    f.add_argument("--camera", default=None, metavar="SPEC", help="camera of PNG targets")
    f.add_argument("--pixels", default=None, metavar="ROWS,COLS", help="camera pixels (default: the PNG's)")
    f.add_argument("--residual", default="sdf", choices=("sdf", "occupancy", "surface"))
    f.add_argument("--solver", default="levenberg_marquardt")
    f.add_argument("--mode", default=None, choices=("fwd", "bwd"))
    f.add_argument("--max-steps", type=int, default=30, metavar="N")
    f.add_argument("--quiet", action="store_true", help="no progress lines")


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--camera: {what} must be {n} numbers separated by commas, got {text!r}") from None
    if len(v) != n:
        raise ValueError(f"--camera: {what} must be {n} numbers separated by commas, got {text!r}")
    return v


def camera_from_spec(spec: str | None, bodies, slot: int, pixels):
    """A Camera from the command line's ``--camera`` text, over the body's world box."""
    from .targets import Camera

    if spec is None:
        raise ValueError("a PNG target needs --camera (ortho for a 2D scene, ortho:AXIS or persp:... in 3D)")
    pts = np.asarray(bodies.world_points()[slot]).reshape(-1, bodies.ndim)
    h = float(np.max(np.asarray(bodies.spacing[slot])) * float(np.asarray(bodies.frame.scale)[slot]))
    lo, hi = pts.min(0) - 0.5 * h, pts.max(0) + 0.5 * h
    kind, _, rest = spec.partition(":")
    if kind == "ortho":
        if bodies.ndim == 2:
            if rest:
                raise ValueError(f"--camera {spec!r}: a 2D scene's camera is just 'ortho'")
            return Camera.orthographic(None, lo, hi, pixels)
        if rest not in ("x", "y", "z"):
            raise ValueError(f"--camera {spec!r}: name the axis to look along: ortho:x, ortho:y or ortho:z")
        a = AXES.index(rest)
        keep = [i for i in range(3) if i != a]
        return Camera.orthographic(a, lo[keep], hi[keep], pixels)
    if kind == "persp":
        parts = rest.split(":")
        if len(parts) != 3:
            raise ValueError(f"--camera {spec!r}: persp:PX,PY,PZ:LX,LY,LZ:FOV")
        return Camera.perspective(
            _floats(parts[0], 3, "the position"), _floats(parts[1], 3, "the look-at"), float(parts[2]), pixels
        )
    raise ValueError(f"--camera {spec!r}: must start with ortho or persp")


def run(args) -> int:
    """Run ``jaxerode fit`` from parsed arguments; returns the exit status."""
    import jax

    jax.config.update("jax_enable_x64", True)  # gradients and Gauss-Newton steps need float64
    import skimage.io

    from jaxerode.scene import load_scene

    from . import report, solve
    from .problem import Problem
    from .targets import Target

    scene = load_scene(args.scene)
    raw, _ = report.raw_scene(args.scene)
    if not scene.bodies:
        raise ValueError(f"{scene.source}: the scene has no [[bodies]]: there is no shape to fit")
    names = [b.name for b in scene.bodies]
    if args.body is None:
        info = scene.bodies[0]
    elif args.body in names:
        info = scene.bodies[names.index(args.body)]
    else:
        raise ValueError(f"--body {args.body!r}: the scene's bodies are {', '.join(names)}")
    bodies = scene.state.bodies
    end = scene.frames * scene.frame_dt
    targets = []
    for spec in args.target:
        path, _, t = spec.partition("@")
        time = float(t) if t else end
        camera = None
        if path.lower().endswith(".png"):
            if not os.path.isfile(path):
                raise FileNotFoundError(2, "No such file or directory", path)
            img = skimage.io.imread(path)
            pixels = tuple(int(x) for x in args.pixels.split(",")) if args.pixels else img.shape[:2]
            camera = camera_from_spec(args.camera, bodies, info.slot, pixels)
        targets.append(Target.from_file(path, time, bodies, info.slot, camera=camera))
    free = [n.strip() for n in args.free.split(",") if n.strip()]
    starts = {}
    for item in filter(None, (s.strip() for s in args.start.split(","))):
        k, eq, v = item.partition("=")
        if not eq:
            raise ValueError(f"--start {item!r}: write NAME=VALUE")
        starts[k.strip()] = float(v)
    unknown = sorted(set(starts) - set(free))
    if unknown:
        raise ValueError(f"--start names {', '.join(unknown)}, which --free does not free")
    problem = Problem(scene, {n: starts.get(n) for n in free}, targets, residual=args.residual)

    def progress(i, loss, values):
        if not args.quiet:
            text = "  ".join(f"{k}={report_value(v)}" for k, v in values.items())
            print(f"fit: iteration {i:3d}  loss {loss:.6g}  {text}", file=sys.stderr, flush=True)

    result = solve.fit(problem, args.solver, args.mode, max_steps=args.max_steps, callback=progress)
    out = args.out
    os.makedirs(out, exist_ok=True)
    fitted = report.fitted_scene(raw, scene, result.values, out)
    fitted.setdefault("scene", {})["description"] = (
        f"{fitted.get('scene', {}).get('description', '')} (fitted: {', '.join(free)})".strip()
    )
    text = report.dumps_toml(fitted)
    report.write_text(os.path.join(out, "fitted.toml"), text)
    summary = result.report()
    summary.update(scene=scene.name, source=scene.source, targets=args.target, free=free, dt=problem.dt)
    report.write_json(os.path.join(out, "report.json"), summary)
    report.write_png(os.path.join(out, "loss.png"), report.loss_curve(result.history))
    sims = problem.jitted_simulate(result.theta)
    starts_sim = problem.jitted_simulate(problem.theta0())
    from . import losses

    for i, (t, b, b0) in enumerate(zip(problem.targets, sims, starts_sim)):
        if t.kind == "silhouette":
            h = float(problem._h[t.slot])
            fit_mask = np.asarray(losses.silhouette(b, t.slot, t.camera, h, problem.samples))
            start_mask = np.asarray(losses.silhouette(b0, t.slot, t.camera, h, problem.samples))
            img = report.overlay(t.data, fit_mask, start_mask)
        else:
            img = report.overlay(
                report.body_mask_image(t.data),
                report.body_mask_image(np.asarray(b.phi[t.slot])),
                report.body_mask_image(np.asarray(b0.phi[t.slot])),
            )
        report.write_png(os.path.join(out, f"compare_{i}.png"), img)
    report.write_shape(sims[-1], info.slot, os.path.join(out, f"fitted_{info.name}"))
    if not args.quiet:
        values = ", ".join(f"{k} = {report_value(v)}" for k, v in result.values.items())
        print(
            f"fit: {result.reason}; {values} after {result.iterations} iterations -> {out}", file=sys.stderr
        )
    return 0


def report_value(v) -> str:
    from .free import describe

    return describe(v)
