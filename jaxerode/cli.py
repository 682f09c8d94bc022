"""The ``jaxerode`` command: run, list and check scenes.

    jaxerode run [SCENE] --out DIR [--frames N] [--resume] [--quiet]
    jaxerode scenes
    jaxerode check SCENE
    jaxerode fit SCENE --target FILE --free NAMES --out DIR   (from the fitting package)

SCENE is a ``.toml`` file or the name of a built-in scene (default ``plume``). Exit status: 0 on
success, 2 for a bad scene or command line (one line on stderr, ``jaxerode: error: ...``), 1 when
the simulation goes unstable (NaN or CFL), 130 when interrupted.

Commands other than ``scenes`` and ``check`` keep their compiled programs on disk between runs
(JAX's persistent compilation cache, for the whole process), so running the same scene again
reuses its largest compilations. The folder is ``$JAXERODE_CACHE``, else
``$XDG_CACHE_HOME/jaxerode/xla``, else ``~/.cache/jaxerode/xla``; ``JAXERODE_CACHE=off`` turns it
off. The folder holds at most ``$JAXERODE_CACHE_MAX_MB`` MiB (default 2048; ``none``: no limit); past
that JAX deletes the programs least recently used. JAX's own setting (``JAX_COMPILATION_CACHE_DIR``,
or ``jax_compilation_cache_dir`` set by a program that embeds ``main``) wins, an empty one
included, and then the size limit is JAX's too; so does a size limit JAX was given
(``JAX_COMPILATION_CACHE_MAX_SIZE``, or ``jax_compilation_cache_max_size`` set by that program).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

PROG = "jaxerode"
# The compilation cache's size limit (MiB) where JAXERODE_CACHE_MAX_MB sets none: without one the
# folder grows with every scene, grid and JAX version a user ever ran.
CACHE_MAX_MB = 2048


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
        default="plume",
        metavar="SCENE",
        help="a .toml scene file or a built-in scene name (default: plume)",
    )
    r.add_argument("--out", required=True, metavar="DIR", help="output folder")
    r.add_argument(
        "--frames",
        type=_positive_int,
        metavar="N",
        help="simulate up to frame N instead of the scene's time.frames",
    )
    r.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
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


def cache_dir(environ=None) -> str | None:
    """The absolute folder of the on-disk compilation cache for ``environ`` (default
    ``os.environ``), or None when ``JAXERODE_CACHE`` is ``off`` or empty.

    ``JAXERODE_CACHE`` may start with ``~`` and may be relative (to the working directory now); a
    relative ``XDG_CACHE_HOME`` is ignored, as the XDG specification asks. Surrounding spaces are
    dropped. ``~`` is the user's home, whatever ``environ`` holds."""
    env = os.environ if environ is None else environ
    path = env.get("JAXERODE_CACHE")
    if path is not None:
        path = path.strip()
        return None if path.lower() in ("", "off") else os.path.abspath(os.path.expanduser(path))
    base = os.path.expanduser(env.get("XDG_CACHE_HOME", "").strip())
    if not os.path.isabs(base):
        base = os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxerode", "xla")


def cache_max_bytes(environ=None) -> int:
    """The size limit (bytes) of the on-disk compilation cache for ``environ`` (default
    ``os.environ``): ``JAXERODE_CACHE_MAX_MB`` MiB, a positive number, or ``none`` for no limit (-1,
    JAX's value for it); ``CACHE_MAX_MB`` when unset. A bad value raises ValueError naming the
    variable and the value."""
    env = os.environ if environ is None else environ
    text = env.get("JAXERODE_CACHE_MAX_MB", "").strip()
    if not text:
        return CACHE_MAX_MB * 2**20
    if text.lower() == "none":
        return -1
    try:
        mb = float(text)
    except ValueError:
        mb = 0.0
    if not 0 < mb < math.inf:  # NaN fails too
        raise ValueError(f"JAXERODE_CACHE_MAX_MB must be a positive number of MiB or 'none', got {text!r}")
    return max(1, int(mb * 2**20))


def _use_compile_cache() -> None:
    import jax

    # JAX_COMPILATION_CACHE_DIR or the embedding program chose (an empty string: no cache).
    if jax.config.jax_compilation_cache_dir is not None:
        return
    path = cache_dir()
    if path is not None:
        limit = cache_max_bytes()
        # A limit JAX was given (JAX_COMPILATION_CACHE_MAX_SIZE, or set by the embedding program)
        # wins, as its folder does; -1, its default, is taken for unset.
        if (
            jax.config.jax_compilation_cache_max_size == -1
            and "JAX_COMPILATION_CACHE_MAX_SIZE" not in os.environ
        ):
            jax.config.update("jax_compilation_cache_max_size", limit)
        # JAX checks the folder when it first writes: an unwritable one only costs the cache
        # (JAX warns), never the run.
        jax.config.update("jax_compilation_cache_dir", path)


def _fail(message: str, status: int) -> int:
    # One line, whatever the message: a shell user or a log reader gets the cause, not a trace.
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)
    return status


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jaxerode`` command; returns (and as a script exits with) the status."""
    args = _parser().parse_args(argv)
    # Imported here so that ``--help`` and argument errors answer without loading JAX.
    from .scene import SceneError, builtin_description, builtin_scenes, load_scene
    from .simulate import SimulationError, run

    # Every command that simulates (run, and plug-ins such as fit) gains from the cache; these two
    # only compile programs under JAX's one-second threshold for keeping one.
    if args.command not in ("scenes", "check"):
        try:
            _use_compile_cache()
        except ValueError as e:  # a bad JAXERODE_CACHE_MAX_MB, before any work
            return _fail(e, 2)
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

        summary = run(scene, args.out, resume=args.resume, progress=not args.quiet, frames=args.frames)
        if not args.quiet:
            ms = summary["ms_per_step"]
            rate = "-" if ms is None else f"{ms:.1f}"
            print(
                f"{scene.name}: {summary['frames']} frames, {summary['total_steps']} steps in "
                f"{summary['wall_time_s']:.1f} s ({rate} ms/step) -> {args.out}",
                file=sys.stderr,
            )
        return 0
    except SceneError as e:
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
    except RuntimeError as e:  # a fit that cannot go on (fitting.solve.FitError)
        return _fail(e, 1)
    except ValueError as e:  # a bad free-parameter name, target or camera (plug-in commands)
        return _fail(e, 2)


def _script() -> None:
    sys.exit(main())


if __name__ == "__main__":
    _script()
