"""``jaxerode fit``: fit a scene's constants to target shapes (a plug-in command of ``jaxerode``,
registered through the ``jaxerode.commands`` entry point, so the core never imports fitting).

    jaxerode fit SCENE --target FILE[:BODY][@TIME] [--target ...] --free erosion.k,erosion.tau_c
                 --out DIR [--start erosion.k=0.01,...] [--range erosion.tau_c=0.1:10,...]
                 [--starts N] [--body NAME] [--camera SPEC] [--pixels ROWS,COLS]
                 [--residual sdf|occupancy|surface|pose] [--solver NAME] [--mode fwd|bwd]
                 [--max-steps N] [--intervals] [--quiet]
    jaxerode fit SCENE --list-free

A target is a mesh (.obj, .stl, .ply, .glb, .off; compared at its vertices, and with ``--residual
surface`` also the simulated surface against the mesh's distance), an outline SVG of
``jaxerode run`` (2D, ``contours/frame_NNNN.svg``; at its points, the same), a signed-distance or occupancy array (.npy,
.npz) on the body grid, a frame file of ``jaxerode run`` (``out/frames/frame_00020.npz:block``, the
body's level set at the frame's own time), or a silhouette (.png) seen by ``--camera``: ``ortho``
(2D scenes: the plane itself), ``ortho:AXIS`` (3D: along x, y or z over the body's box), or
``persp:PX,PY,PZ:LX,LY,LZ:FOV`` (position, look-at, vertical field of view in degrees). TIME is in
seconds, required for every target but a frame file. Writes DIR/fitted.toml (the scene with the
fitted values), DIR/report.json, DIR/loss.png, DIR/compare_<i>.png (cropped to the body: target
outline red, fit outline green, start outline grey) and the fitted shape (DIR/fitted_<body>.obj or
.svg).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

NAME = "fit"
AXES = "xyz"


def register(sub) -> None:
    """Add the ``fit`` command to the ``jaxerode`` argument parser's subparsers."""
    from .solve import SOLVERS

    f = sub.add_parser(
        NAME,
        help="fit a scene's constants to target shapes (optimistix)",
        description="Fit a scene's constants to target shapes. Solvers: "
        + ", ".join(SOLVERS)
        + ". jaxerode fit SCENE --list-free names the constants a scene can fit, with their ranges.",
    )
    f.add_argument("scene", metavar="SCENE", help="a .toml scene file or a built-in scene name")
    f.add_argument(
        "--target",
        action="append",
        metavar="FILE[:BODY][@TIME]",
        help="a target shape at TIME seconds (a frame file of jaxerode run carries its own time)",
    )
    f.add_argument("--free", metavar="NAMES", help="comma-separated free parameters (see --list-free)")
    f.add_argument("--out", metavar="DIR", help="output folder")
    f.add_argument("--list-free", action="store_true", help="list the scene's free parameters and exit")
    f.add_argument("--start", default="", metavar="NAME=VALUE,...", help="start values (physical units)")
    f.add_argument("--range", default="", metavar="NAME=LO:HI,...", help="ranges (physical units)")
    f.add_argument(
        "--starts", type=int, default=None, metavar="N", help="starts to screen (default 8 for few constants)"
    )
    f.add_argument("--body", metavar="NAME", help="the body the targets show (default: the first)")
    f.add_argument("--camera", default=None, metavar="SPEC", help="camera of PNG targets")
    f.add_argument("--pixels", default=None, metavar="ROWS,COLS", help="camera pixels (default: the PNG's)")
    f.add_argument(
        "--residual",
        default="sdf",
        choices=("sdf", "occupancy", "surface", "pose"),
        help="how shapes are compared (default sdf); surface: two-sided, and mesh or outline targets "
        "also compare the simulated surface against their distance; pose: a frame file's target is "
        "the body's pose (position and orientation), for rigid-body constants",
    )
    f.add_argument(
        "--solver",
        default="levenberg_marquardt",
        choices=SOLVERS,
        metavar="SOLVER",
        help="one of " + ", ".join(SOLVERS) + " (default levenberg_marquardt)",
    )
    f.add_argument("--mode", default=None, choices=("fwd", "bwd"))
    f.add_argument("--max-steps", type=int, default=30, metavar="N")
    f.add_argument("--quiet", action="store_true", help="no progress lines")
    f.add_argument(
        "--intervals",
        action="store_true",
        help="also profile-likelihood 95%% intervals of the fitted constants (a few re-fits each)",
    )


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


def _split_target(spec: str) -> tuple[str, str | None, float | None]:
    """``FILE[:BODY][@TIME]`` -> (file, body, time)."""
    path, at, t = spec.rpartition("@")
    if not at:
        path, t = spec, ""
    body = None
    if ":" in os.path.basename(path):
        head, _, body = path.rpartition(":")
        if head.lower().endswith(".npz"):
            path = head
        else:
            body = None
    if t:
        try:
            when = float(t)
        except ValueError:
            raise ValueError(
                f"--target {spec!r}: the time after @ must be a number of seconds, got {t!r}"
            ) from None
    else:
        when = None
    return path, body, when


def _pairs(text: str, flag: str) -> dict[str, str]:
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        k, eq, v = item.partition("=")
        if not eq:
            raise ValueError(f"{flag} {item!r}: write NAME=VALUE")
        out[k.strip()] = v.strip()
    return out


def _clock(seconds: float) -> str:
    if not seconds == seconds:  # NaN: not known yet
        return "?"
    seconds = max(0, int(seconds))
    return f"{seconds // 60}:{seconds % 60:02d}"


def list_free(scene) -> str:
    """The scene's free parameters, one a line: name, current value, unit, default range."""
    from .free import available, resolve

    lines = []
    for name in available(scene):
        try:
            f = resolve(scene, name)
        except ValueError as e:  # e.g. a log constant whose scene value is 0
            lines.append(f"{name:34s} ({e})")
            continue
        value = report_value(f.start if f.shape else float(f.start))
        rng = f"[{f.bounds[0]:g}, {f.bounds[1]:g}]" if f.bounds else "unbounded"
        lines.append(f"{name:34s} {value:>14s}  {f.transform:8s} {rng:24s} {f.unit}")
    return "\n".join(lines)


def run(args) -> int:
    """Run ``jaxerode fit`` from parsed arguments; returns the exit status."""
    t_start = time.perf_counter()
    say = (
        (lambda text: None)
        if args.quiet
        else (
            lambda text: print(
                f"fit [{_clock(time.perf_counter() - t_start)}] {text}", file=sys.stderr, flush=True
            )
        )
    )
    say("loading the scene and the targets...")
    import jax

    jax.config.update("jax_enable_x64", True)  # gradients and Gauss-Newton steps need float64
    from jaxerode.scene import load_scene

    from . import report, solve
    from .problem import Problem
    from .targets import Target, frame_bodies, read_image

    scene = load_scene(args.scene)
    if args.list_free:
        print(list_free(scene))
        return 0
    for flag, value in (("--target", args.target), ("--free", args.free), ("--out", args.out)):
        if not value:
            raise ValueError(f"{flag} is required (jaxerode fit SCENE --target FILE --free NAMES --out DIR)")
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
    targets = []
    for spec in args.target:
        path, body, when = _split_target(spec)
        camera = None
        if path.lower().endswith(".png"):
            if not os.path.isfile(path):
                raise FileNotFoundError(2, "No such file or directory", path)
            # Checked and decoded before any work: a corrupt file or a decompression bomb is a
            # one-line ValueError naming it (exit status 2), never a traceback.
            img = read_image(path)
            pixels = tuple(int(x) for x in args.pixels.split(",")) if args.pixels else img.shape[:2]
            camera = camera_from_spec(args.camera, bodies, info.slot, pixels)
        if path.lower().endswith(".npz") and os.path.isfile(path) and frame_bodies(path):
            body = body or info.name  # a frame file of jaxerode run: the fitted body's level set
        g = scene.config.grid
        domain = (tuple(g.origin), tuple(o + n * h for o, n, h in zip(g.origin, g.shape, g.spacing)))
        # --residual surface: mesh and outline targets become two-sided (their distance too)
        mesh_as = {"surface": "surface", "pose": "pose"}.get(args.residual, "points")
        if mesh_as == "pose" and not (path.lower().endswith(".npz") and frame_bodies(path)):
            raise ValueError(f"--residual pose: {path} is not a frame file of jaxerode run")
        target = Target.from_file(
            path, when, bodies, info.slot, camera=camera, body=body, bounds=domain, mesh_as=mesh_as
        )
        targets.append(target)
        say(f"target {path}: body {info.name!r} at t = {target.time:g} s")
    free = [n.strip() for n in args.free.split(",") if n.strip()]
    starts = {k: float(v) for k, v in _pairs(args.start, "--start").items()}
    ranges = {}
    for k, v in _pairs(args.range, "--range").items():
        lo, colon, hi = v.partition(":")
        try:
            ranges[k] = (float(lo), float(hi))
        except ValueError:
            raise ValueError(f"--range {k}={v!r}: write NAME=LO:HI with two numbers") from None
        if not colon:
            raise ValueError(f"--range {k}={v!r}: write NAME=LO:HI")
    unknown = sorted((set(starts) | set(ranges)) - set(free))
    if unknown:
        raise ValueError(f"--start or --range names {', '.join(unknown)}, which --free does not free")
    spec = {n: {"start": starts.get(n), "bounds": ranges.get(n)} for n in free}
    problem = Problem(scene, spec, targets, residual="sdf" if args.residual == "pose" else args.residual)
    plan = problem.plan
    say(
        f"plan: {plan.steps()} steps over {plan.frames} frames of {plan.frame_dt:g} s (as jaxerode run takes them)"
    )

    def progress(p):
        text = "  ".join(f"{k}={report_value(v)}" for k, v in p.values.items())
        mark = "accepted" if p.accepted else "rejected"
        run = f" run {p.run}/{p.runs}" if p.runs > 1 else ""
        say(
            f"iteration {p.iteration:3d}/{p.max_steps}{run}  loss {p.loss:.6g}  {mark}  {text}  "
            f"ETA <= {_clock(p.eta_s)}" + ("  (substeps re-planned)" if p.replanned else "")
        )

    result = solve.fit(
        problem,
        args.solver,
        args.mode,
        max_steps=args.max_steps,
        callback=progress,
        starts=args.starts,
        log=say,
    )
    intervals, intervals_note = None, "not asked (--intervals)"
    if args.intervals and result.standard_errors is not None:
        say("profile-likelihood intervals (re-fits of the other constants)...")
        intervals, intervals_note = solve.profile_intervals(problem, result)
    elif args.intervals:
        intervals_note = f"none: {result.errors_note}"
    say("writing the report and pictures...")
    out = args.out
    os.makedirs(out, exist_ok=True)
    fitted = report.fitted_scene(raw, scene, result.values, out)
    fitted.setdefault("scene", {})["description"] = (
        f"{fitted.get('scene', {}).get('description', '')} (fitted: {', '.join(free)})".strip()
    )
    text = report.dumps_toml(fitted)
    report.write_text(os.path.join(out, "fitted.toml"), text)
    summary = result.report()
    summary.update(
        scene=scene.name,
        source=scene.source,
        targets=args.target,
        target_times=[t.time for t in problem.targets],
        free=free,
        substeps=list(problem.plan.substeps),
        frame_dt=problem.plan.frame_dt,
        intervals=intervals,
        intervals_note=intervals_note,
    )
    report.write_json(os.path.join(out, "report.json"), summary)
    report.write_loss_plot(os.path.join(out, "loss.png"), result.history)
    sims = problem.jitted_simulate(result.theta)
    starts_sim = problem.jitted_simulate(problem.theta0())
    from . import losses

    for i, (t, b, b0) in enumerate(zip(problem.targets, sims, starts_sim)):
        if t.kind == "pose":  # no shape to draw: the shapes at the target's pose are the fit's own
            continue
        if t.kind == "silhouette":
            h = float(problem._h[t.slot])
            fit_mask = np.asarray(losses.silhouette(b, t.slot, t.camera, h, problem.samples))
            start_mask = np.asarray(losses.silhouette(b0, t.slot, t.camera, h, problem.samples))
            img = report.outlines(t.data - 0.5, fit_mask - 0.5, start_mask - 0.5, crop=False)
        elif t.kind == "points":
            drawn = report.points_field(t.data, b, t.slot)
            img = report.outlines(
                drawn, -np.asarray(b.phi[t.slot]), -np.asarray(b0.phi[t.slot]), target_is_edge=True
            )
        else:
            img = report.outlines(-t.data, -np.asarray(b.phi[t.slot]), -np.asarray(b0.phi[t.slot]))
        report.write_png(os.path.join(out, f"compare_{i}.png"), img)
    report.write_shape(sims[-1], info.slot, os.path.join(out, f"fitted_{info.name}"))
    values = ", ".join(f"{k} = {report_value(v)}" for k, v in result.values.items())
    if result.standard_errors:
        values += " (standard errors " + ", ".join(f"{v:.3g}" for v in result.standard_errors.values()) + ")"
    if intervals:
        values += "; 95% profile intervals " + ", ".join(
            f"{k} in [{lo:.4g}, {hi:.4g}]" for k, (lo, hi) in intervals.items()
        )
    say(f"{result.reason}; {values} after {result.iterations} iterations -> {out}")
    return 0


def report_value(v) -> str:
    from .free import describe

    return describe(v)
