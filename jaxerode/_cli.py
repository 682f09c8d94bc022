"""The ``jaxerode`` command: run, list and check scenes.

    jaxerode run [SCENE] --out DIR [--frames N] [--resume] [--overwrite] [--quiet]
    jaxerode scenes
    jaxerode check SCENE
    jaxerode fit SCENE --target FILE --free NAMES --out DIR   (from the fitting package)

SCENE is a ``.toml`` file or the name of a built-in scene (default ``stream3d``). Exit status: 0 on
success, 2 for a bad scene, command line or output folder (one line on stderr,
``jaxerode: error: ...``), 1 when the simulation goes unstable (NaN or CFL) or an output cannot be
written, 130 when interrupted.

Commands other than ``scenes`` and ``check`` keep their compiled programs on disk between runs
(JAX's persistent compilation cache, for the whole process), so running the same scene again
reuses its largest compilations. The folder is ``$JAXERODE_CACHE``, else
``$XDG_CACHE_HOME/jaxerode/xla``, else ``~/.cache/jaxerode/xla``; ``JAXERODE_CACHE=off`` turns it
off. The folder holds at most ``$JAXERODE_CACHE_MAX_MB`` MiB (default 2048; ``none``: no limit); past
that JAX deletes the programs least recently used. JAX's own setting (``JAX_COMPILATION_CACHE_DIR``,
or ``jax_compilation_cache_dir`` set by a program that embeds ``main``) wins, an empty one
included, and then the size limit is JAX's too; so does a size limit JAX was given
(``JAX_COMPILATION_CACHE_MAX_SIZE``, or ``jax_compilation_cache_max_size`` set by that program).
Those commands also set ``EQX_ON_ERROR=nan`` unless it is set (:func:`jaxerode.cacheable_gradients`),
so that the gradient programs of ``fit`` are kept too.
"""

from __future__ import annotations

import argparse
import sys

# Re-exported: plug-ins and the tests read the command's settings here.
from ._cache import CACHE_MAX_MB, cache_dir, cache_max_bytes, cacheable_gradients, use_compile_cache  # noqa: F401

PROG = "jaxerode"


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid integer: {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Differentiable fluid and erosion simulation in JAX.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    r = sub.add_parser("run", help="simulate a scene and write its frames, previews and summary")
    r.add_argument(
        "scene",
        nargs="?",
        default="stream3d",
        metavar="SCENE",
        help="a .toml scene file or a built-in scene name (default: stream3d)",
    )
    r.add_argument("--out", required=True, metavar="DIR", help="output folder")
    r.add_argument(
        "--frames",
        type=_positive_int,
        metavar="N",
        help="simulate up to frame N instead of the scene's time.frames",
    )
    r.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
    r.add_argument(
        "--overwrite", action="store_true", help="replace another scene's outputs in DIR (refused without)"
    )
    r.add_argument("--quiet", action="store_true", help="no progress line")
    sub.add_parser("scenes", help="list the built-in scenes")
    c = sub.add_parser("check", help="validate a scene and print a one-line summary")
    c.add_argument("scene", metavar="SCENE", help="a .toml scene file or a built-in scene name")
    for plugin in _plugins():
        plugin.register(sub)
    return p


def _plugins() -> list:
    """Commands that other installed packages add (entry points in the group
    ``jaxerode.commands``; the ``fitting`` package adds ``fit``). Each is a module with
    ``NAME``, ``register(subparsers)`` and ``run(args) -> status``; the core never imports them
    by name."""
    from importlib.metadata import entry_points

    found = []
    for ep in entry_points(group="jaxerode.commands"):
        try:
            found.append(ep.load())
        except ImportError:  # a broken plug-in must not take the core commands down with it
            continue
    return found


def _fail(message: str, status: int) -> int:
    # One line, whatever the message: a shell user or a log reader gets the cause, not a trace.
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)
    return status


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jaxerode`` command; returns (and as a script exits with) the status."""
    args = _parser().parse_args(argv)
    # Imported here so that ``--help`` and argument errors answer without loading JAX.
    from .scene import SceneError, builtin_description, builtin_scenes, load_scene
    from .outputs import OutputError
    from .simulate import SimulationError, run

    # Every command that simulates (run, and plug-ins such as fit) gains from the cache; these two
    # only compile programs under JAX's one-second threshold for keeping one.
    if args.command not in ("scenes", "check"):
        try:
            use_compile_cache()  # the command's folder and limit unless JAX has its own
        except ValueError as e:  # a bad JAXERODE_CACHE_MAX_MB, before any work
            return _fail(e, 2)
        cacheable_gradients()  # so that fit's gradients are kept on disk too
    try:
        if args.command == "scenes":
            for name in builtin_scenes():
                print(f"{name:12s} {builtin_description(name)}")
            return 0
        for plugin in _plugins():
            if args.command == plugin.NAME:
                return plugin.run(args)
        scene = load_scene(args.scene)
        if args.command == "check":
            print(scene.summary_line())
            return 0

        summary = run(
            scene,
            args.out,
            resume=args.resume,
            overwrite=args.overwrite,
            progress=not args.quiet,
            frames=args.frames,
        )
        if not args.quiet:
            ms = summary["ms_per_step"]
            rate = "-" if ms is None else f"{ms:.1f}"
            print(
                f"{scene.name}: {summary['frames']} frames, {summary['total_steps']} steps in "
                f"{summary['wall_time_s']:.1f} s ({rate} ms/step) -> {args.out}",
                file=sys.stderr,
            )
        return 0
    except (SceneError, OutputError) as e:
        return _fail(e, 2)
    except SimulationError as e:
        return _fail(e, 1)
    except FileNotFoundError as e:
        return _fail(f"{e.filename}: {e.strerror}" if e.filename else e, 2)
    except KeyboardInterrupt:
        return _fail(
            f"interrupted; continue with: {PROG} run {args.scene} --out {args.out} --resume"
            if args.command == "run"
            else "interrupted",
            130,
        )
    except OSError as e:  # writing the outputs: a full disk, a read-only folder
        return _fail(f"{e.filename}: {e.strerror}" if e.filename else e, 1)
    except MemoryError:
        return _fail(
            "out of memory; use a smaller grid (grid.shape, bodies.cells) or fewer fields"
            + (f" (outputs so far in {args.out})" if getattr(args, "out", None) else ""),
            1,
        )
    except RecursionError:
        return _fail("nesting too deep (a scene's tables or CSG tree)", 2)
    except RuntimeError as e:  # a fit that cannot go on (fitting.solve.FitError)
        return _fail(e, 1)
    except ValueError as e:  # a bad free-parameter name, target or camera (plug-in commands)
        return _fail(e, 2)


def _script() -> None:
    sys.exit(main())


if __name__ == "__main__":
    _script()
