"""Run the settling tank and close its sediment mass budget from summary.json.

    python examples/settling_tank/run.py [--out DIR] [--frames N]

The summary records per frame the suspended mass, the ground body's mass and the instantaneous
sediment mass flows through the inflow and the open outlet (kg/s per metre of depth in 2D). Mass
conservation says

    ground(t) - ground(0) + suspended(t) - suspended(0) + outflow(0..t) = inflow(0..t),

with the flows integrated over time by the trapezoidal rule between frames. The script prints each
term and the relative imbalance at a few frames.
"""

from __future__ import annotations

import argparse
import os

import jaxerode as je

HERE = os.path.dirname(os.path.abspath(__file__))


def budget(summary: dict) -> list[dict]:
    """Per frame: the terms of the sediment mass budget (kg/m) and the imbalance."""
    rows, inflow, outflow = [], 0.0, 0.0
    first = summary["per_frame"][0]["sediment"]
    prev = None
    for rec in summary["per_frame"]:
        sed = rec["sediment"]
        if prev is not None:
            dt = rec["t"] - prev["t"]
            inflow += 0.5 * dt * (sed["inflow_rate"] + prev["sediment"]["inflow_rate"])
            outflow += 0.5 * dt * (sed["outflow_rate"] + prev["sediment"]["outflow_rate"])
        prev = rec
        deposited = sed["ground_mass"] - first["ground_mass"]
        suspended = sed["suspended_mass"] - first["suspended_mass"]
        held = deposited + suspended + outflow
        rows.append(
            {
                "frame": rec["frame"],
                "t": rec["t"],
                "inflow": inflow,
                "deposited": deposited,
                "suspended": suspended,
                "outflow": outflow,
                "imbalance": (held - inflow) / inflow if inflow > 0 else 0.0,
            }
        )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=os.path.join("out", "settling_tank"), help="output folder")
    p.add_argument("--frames", type=int, default=None, help="simulate up to this frame")
    args = p.parse_args(argv)
    scene = je.load_scene(os.path.join(HERE, "scene.toml"))
    summary = je.simulate.run(scene, args.out, frames=args.frames)
    rows = budget(summary)
    print(f"{'t (s)':>6} {'in':>8} {'deposited':>10} {'suspended':>10} {'out':>8} {'imbalance':>10}   (kg/m)")
    for r in rows[:: max(1, len(rows) // 8)] + [rows[-1]]:
        print(
            f"{r['t']:6.1f} {r['inflow']:8.3f} {r['deposited']:10.3f} {r['suspended']:10.3f} "
            f"{r['outflow']:8.4f} {100 * r['imbalance']:9.2f}%"
        )
    print(f"wall time {summary['wall_time_s']:.1f} s, {summary['total_steps']} steps -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
