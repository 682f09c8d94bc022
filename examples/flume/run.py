"""Run the flume (2D, or the 3D variant with --3d) and print its sediment budget from summary.json.

    python examples/flume/run.py [--3d] [--out DIR] [--frames N]

Erosion moves mass from the block into suspension and deposition from suspension onto the ground
bodies, exactly (the sediment law's mass exchange); no sediment enters through the
inflow, and what reaches the open outlet leaves. So

    solids(t) + suspended(t) + outflow(0..t) = solids(0) + suspended(0),

with the outlet's flow integrated over time by the trapezoidal rule between frames. The script
prints each body's mass change, the suspended mass, the outflow and the imbalance at a few frames.
"""

from __future__ import annotations

import argparse
import os

import jaxerode as je

HERE = os.path.dirname(os.path.abspath(__file__))


def budget(summary: dict) -> list[dict]:
    rows, outflow, prev = [], 0.0, None
    first = summary["per_frame"][0]
    names = list(first["bodies"])
    for rec in summary["per_frame"]:
        sed = rec["sediment"]
        if prev is not None:
            outflow += 0.5 * (rec["t"] - prev["t"]) * (sed["outflow_rate"] + prev["sediment"]["outflow_rate"])
        prev = rec
        change = {n: rec["bodies"][n]["mass"] - first["bodies"][n]["mass"] for n in names}
        suspended = sed["suspended_mass"] - first["sediment"]["suspended_mass"]
        eroded = -sum(min(c, 0.0) for c in change.values())
        total = sum(change.values()) + suspended + outflow
        rows.append(
            {
                "t": rec["t"],
                **change,
                "suspended": suspended,
                "outflow": outflow,
                "imbalance": total / eroded if eroded > 0 else 0.0,
            }
        )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--3d", dest="three", action="store_true", help="the 3D variant (scene3d.toml)")
    p.add_argument("--out", default=None, help="output folder (default out/flume or out/flume3d)")
    p.add_argument("--frames", type=int, default=None, help="simulate up to this frame")
    args = p.parse_args(argv)
    name = "scene3d.toml" if args.three else "scene.toml"
    out = args.out or os.path.join("out", "flume3d" if args.three else "flume")
    scene = je.load_scene(os.path.join(HERE, name))
    summary = je.simulate.run(scene, out, frames=args.frames)
    rows = budget(summary)
    unit = "kg" if scene.config.grid.ndim == 3 else "kg/m"
    names = [b.name for b in scene.bodies]
    print(
        f"{'t (s)':>6} "
        + " ".join(f"{n:>10}" for n in names)
        + f" {'suspended':>10} {'out':>8} {'imbalance':>10}   ({unit})"
    )
    for r in rows[:: max(1, len(rows) // 8)] + [rows[-1]]:
        cols = " ".join(f"{r[n]:10.3f}" for n in names)
        print(f"{r['t']:6.1f} {cols} {r['suspended']:10.3f} {r['outflow']:8.4f} {100 * r['imbalance']:9.2f}%")
    print("(body columns: mass change since t = 0; imbalance: the budget's remainder over the mass eroded)")
    print(f"wall time {summary['wall_time_s']:.1f} s, {summary['total_steps']} steps -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
