#!/usr/bin/env python
"""Draw ``target_silhouette.png``, the art-direction target of ``art_direct.py``: the flume's block
(x 0.3..0.5 m, y 0.03..0.17 m) with a round bite of radius 0.1 m taken out of its upstream top
corner, where the channel flow (from the left) erodes. Black = solid on white, in the pixels of
``art_direct.camera()`` (row 0 at the top). Erosion only removes material, so the target lies inside
the start block: it is reachable by lowering the critical shear stress in the bite.

    python examples/fitting/make_target.py [--out examples/fitting/target_silhouette.png]
"""

import argparse
import os

import numpy as np
import skimage.draw
import skimage.io

HERE = os.path.dirname(os.path.abspath(__file__))
# the body grid's box of cell centres in fitting.scenes.flume (24 x 20 cells of 1/64 m at (0.4, 0.1))
LO, HI = (0.2203125, -0.0484375), (0.5796875, 0.2484375)
PIXELS = (30, 36)
BLOCK = ((0.3, 0.03), (0.5, 0.17))  # the start block's corners (m)
BITE = ((0.3, 0.17), 0.1)  # centre and radius of the bite (m)


def to_pixel(x, y):
    """World (x, y) -> fractional (row, col) of the image, row 0 at the top (pixel centres at .0)."""
    rows, cols = PIXELS
    col = (x - LO[0]) / (HI[0] - LO[0]) * cols - 0.5
    row = (HI[1] - y) / (HI[1] - LO[1]) * rows - 0.5
    return row, col


def draw() -> np.ndarray:
    """The target mask, ``PIXELS``, 1 = solid: pixel centres inside the block and outside the bite."""
    solid = np.zeros(PIXELS, bool)
    (x0, y0), (x1, y1) = BLOCK
    r0, c0 = to_pixel(x0, y1)
    r1, c1 = to_pixel(x1, y0)
    rr, cc = skimage.draw.rectangle(
        (int(np.ceil(r0)), int(np.ceil(c0))), (int(np.floor(r1)), int(np.floor(c1))), shape=PIXELS
    )
    solid[rr, cc] = True
    (bx, by), radius = BITE
    br, bc = to_pixel(bx, by)
    pix = (HI[0] - LO[0]) / PIXELS[1]
    rr, cc = skimage.draw.disk((br, bc), radius / pix, shape=PIXELS)
    solid[rr, cc] = False
    return solid


def main():
    ap = argparse.ArgumentParser(description="draw the art-direction target silhouette")
    ap.add_argument("--out", default=os.path.join(HERE, "target_silhouette.png"))
    args = ap.parse_args()
    solid = draw()
    skimage.io.imsave(args.out, np.where(solid, 0, 255).astype(np.uint8), check_contrast=False)
    print(f"wrote {args.out}: {PIXELS[0]} x {PIXELS[1]} pixels, {int(solid.sum())} solid")


if __name__ == "__main__":
    main()
