"""Render the 3D flume's block seen from above: the height of its surface over each (x, z) column at
two frames, side by side, as a PNG (no plotting library needed).

    python examples/flume/heightmap.py out/flume3d [--frames 0 30] [--png out/flume3d/heightmap.png]

The height is read from the block's level set in the frame files (``bodies/block/phi``): the highest
zero crossing of phi along y in each column, in the body's local coordinates, drawn with the viridis
map from the floor (dark) to the block's initial top (bright).
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import skimage.io

from jaxerode.outputs import colormap


def heights(path: str, body: str = "block") -> np.ndarray:
    """Top of the body's solid over each (x, z) column of its grid (world y), NaN where it is absent."""
    with np.load(path) as f:
        phi = f[f"bodies/{body}/phi"]
        h, o = f[f"bodies/{body}/spacing"], f[f"bodies/{body}/origin"]
        t = f[f"bodies/{body}/translation"]
    y = o[1] + (np.arange(phi.shape[1]) + 0.5) * h[1]
    inside = phi < 0
    top = np.full(phi.shape[::2], np.nan)
    for i in range(phi.shape[0]):
        for k in range(phi.shape[2]):
            col = phi[i, :, k]
            js = np.flatnonzero(inside[i, :, k])
            if js.size == 0:
                continue
            j = js[-1]
            frac = col[j] / (col[j] - col[j + 1]) if j + 1 < col.size else 0.0
            top[i, k] = y[j] + frac * h[1] + t[1]
    return top


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", help="the run's output folder")
    p.add_argument("--frames", type=int, nargs=2, default=(0, 30))
    p.add_argument("--png", default=None)
    p.add_argument("--scale", type=int, default=6, help="pixels per body cell")
    args = p.parse_args(argv)
    tops = [heights(os.path.join(args.out, "frames", f"frame_{k:05d}.npz")) for k in args.frames]
    high = float(np.nanmax(tops[0]))
    # the block's own part of the stacked grid (it is padded to the largest body's cells)
    cols = np.flatnonzero(np.any(np.isfinite(tops[0]), axis=1))
    lo, hi = max(cols[0] - 2, 0), cols[-1] + 3
    panels = []
    for top in (t[lo:hi] for t in tops):
        rgb = colormap(np.nan_to_num(top, nan=0.0), "viridis", 0.0, high)
        rgb[np.isnan(top) | (top <= 0.0)] = 255  # no block above the floor: white
        img = np.transpose(rgb, (1, 0, 2))[::-1]  # rows along z (top row: largest z), columns along x
        panels.append(np.repeat(np.repeat(img, args.scale, 0), args.scale, 1))
    gap = np.full((panels[0].shape[0], 2 * args.scale, 3), 255, np.uint8)
    png = args.png or os.path.join(args.out, "heightmap.png")
    skimage.io.imsave(png, np.concatenate([panels[0], gap, panels[1]], axis=1), check_contrast=False)
    print(f"{png}: block top, frames {args.frames[0]} and {args.frames[1]} (floor 0 to {high:.3f} m)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
