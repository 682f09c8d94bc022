#!/usr/bin/env python
"""Time per step of the built-in scenes' rollouts, optionally against another checkout.

Loads each built-in scene named by ``--scenes`` (its own grid, bodies, fields and time step), spins
it up for ``--warmup`` calls, then times ``--rounds`` calls of one jitted ``jaxerode.rollout`` of
``--steps`` steps from the same spun-up state (the scene's dtype; float32 for the built-ins).
Prints one JSON object per scene on stdout: ``ms_per_step`` (median over the rounds, ``_min`` and
``_max``), the scene's grid and whether it has bodies, and the load average.

With ``--against CHECKOUT`` the other checkout's ``jaxerode`` runs the same scene in the same
process (copied and imported as ``jaxerode_against``), the two alternating call by call, and the
line adds ``against_ms_per_step`` (and its ``_min``), ``against_code`` (that checkout's commit) and
``against_over_this``. Interleaving in one process is what makes a comparison meaningful on a
shared host whose speed drifts between runs.

    python benchmarks/scenes.py                                  # rock3d and dissolve
    python benchmarks/scenes.py --scenes rock3d --against /path/to/other/checkout
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import emit, interleaved, load_against, load_avg, log, machine, spread


def _runner(je, name: str, steps: int, warmup: int):
    """A zero-argument function running ``steps`` steps of scene ``name`` with package ``je``."""
    import jax

    scene = je.load_scene(name)
    config, params = scene.config, scene.params
    run = jax.jit(lambda s, p: je.rollout(s, p, config, steps))
    state = scene.state
    for _ in range(warmup):
        state = jax.block_until_ready(run(state, params))
    info = {"grid": list(config.grid.shape), "bodies": state.bodies is not None, "steps_per_call": steps}
    return (lambda: jax.block_until_ready(run(state, params))), info


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenes", default="rock3d,dissolve", help="comma-separated built-in scenes")
    p.add_argument("--steps", type=int, default=8, help="steps per timed call (default 8)")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls first (default 2)")
    p.add_argument("--rounds", type=int, default=9, help="timed calls of each version (default 9)")
    p.add_argument("--against", help="another checkout, timed alternately in this process")
    args = p.parse_args(argv)

    import jaxerode

    other, other_code = load_against(os.path.abspath(args.against)) if args.against else (None, None)
    known = jaxerode.scene.builtin_scenes()
    names = args.scenes.split(",")
    unknown = [n for n in names if n not in known]
    if unknown:  # before any work, so no run stops half-way
        p.error(f"unknown scenes {unknown}; built-in: {', '.join(known)}")
    info_machine = machine()
    for name in names:
        log(f"{name} ...")
        row = {"case": name, "load_avg_1min_before": load_avg()}
        t0 = time.perf_counter()
        versions = {"this": _runner(jaxerode, name, args.steps, args.warmup)}
        if other is not None:
            versions["against"] = _runner(other, name, args.steps, args.warmup)
        row.update(versions["this"][1])
        row["setup_s"] = round(time.perf_counter() - t0, 1)
        times = interleaved({k: v[0] for k, v in versions.items()}, args.rounds, per_call=args.steps)
        for k, prefix in (("this", ""), ("against", "against_")):
            if k in times:
                row.update(spread(times[k], prefix))
        if other is not None:
            row["against_code"] = other_code
            row["against_over_this"] = round(row["against_ms_per_step"] / row["ms_per_step"], 3)
        row["rounds"] = args.rounds
        row["load_avg_1min_after"] = load_avg()
        emit(row, info_machine)
    return 0


if __name__ == "__main__":
    sys.exit(main())
