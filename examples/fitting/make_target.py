#!/usr/bin/env python
"""Draw the art-direction targets of ``art_direct.py``: the flume's block (x 0.3..0.5 m,
y 0.03..0.17 m) with material taken away where the channel flow (from the left) can erode it.
Black = solid on white, in the pixels of ``art_direct.camera()`` (row 0 at the top). Erosion only
removes material, so each target lies inside the start block: it is reached by lowering the
critical shear stress where the material must go and raising it elsewhere.

* ``bite`` (``target_silhouette.png``, shipped beside this script): a round bite of radius 0.1 m
  out of the upstream top corner;
* ``bite_downstream`` (``tests/data/art_bite_downstream.png``): a bite of radius 0.1 m out of
  the downstream top corner, in the block's wake;
* ``groove`` (``tests/data/art_groove.png``): a round groove of radius 0.08 m in the middle of
  the top face.

    python examples/fitting/make_target.py [--name bite] [--out PATH] [--scale 1]

``--scale`` multiplies the pixels per axis (the same box).
"""

import argparse
import os

import numpy as np
import skimage.draw
import skimage.io

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
# the body grid's box of cell centres in fitting.scenes.flume (24 x 20 cells of 1/64 m at (0.4, 0.1))
LO, HI = (0.2203125, -0.0484375), (0.5796875, 0.2484375)
PIXELS = (30, 36)
BLOCK = ((0.3, 0.03), (0.5, 0.17))  # the start block's corners (m)
# name -> (the discs taken away: centre (m), radius (m)), the file it is written to by default
TARGETS = {
    "bite": ((((0.3, 0.17), 0.1),), os.path.join(HERE, "target_silhouette.png")),
    "bite_downstream": (
        (((0.5, 0.17), 0.1),),
        os.path.join(ROOT, "tests", "data", "art_bite_downstream.png"),
    ),
    "groove": ((((0.4, 0.17), 0.08),), os.path.join(ROOT, "tests", "data", "art_groove.png")),
}


def to_pixel(x, y, pixels=PIXELS):
    """World (x, y) -> fractional (row, col) of the image, row 0 at the top (pixel centres at .0)."""
    rows, cols = pixels
    col = (x - LO[0]) / (HI[0] - LO[0]) * cols - 0.5
    row = (HI[1] - y) / (HI[1] - LO[1]) * rows - 0.5
    return row, col


def draw(name: str = "bite", scale: int = 1) -> np.ndarray:
    """The target mask (``PIXELS`` times ``scale``), 1 = solid: pixel centres inside the block and
    outside the target's discs."""
    pixels = (PIXELS[0] * scale, PIXELS[1] * scale)
    solid = np.zeros(pixels, bool)
    (x0, y0), (x1, y1) = BLOCK
    r0, c0 = to_pixel(x0, y1, pixels)
    r1, c1 = to_pixel(x1, y0, pixels)
    rr, cc = skimage.draw.rectangle(
        (int(np.ceil(r0)), int(np.ceil(c0))), (int(np.floor(r1)), int(np.floor(c1))), shape=pixels
    )
    solid[rr, cc] = True
    pix = (HI[0] - LO[0]) / pixels[1]
    for (bx, by), radius in TARGETS[name][0]:
        br, bc = to_pixel(bx, by, pixels)
        rr, cc = skimage.draw.disk((br, bc), radius / pix, shape=pixels)
        solid[rr, cc] = False
    return solid


def main():
    ap = argparse.ArgumentParser(description="draw an art-direction target silhouette")
    ap.add_argument("--name", default="bite", choices=sorted(TARGETS))
    ap.add_argument("--out", default=None, help="default: the target's shipped file")
    ap.add_argument("--scale", type=int, default=1, help="pixels per axis times this")
    args = ap.parse_args()
    out = args.out or TARGETS[args.name][1]
    solid = draw(args.name, args.scale)
    skimage.io.imsave(out, np.where(solid, 0, 255).astype(np.uint8), check_contrast=False)
    print(f"wrote {out}: {solid.shape[0]} x {solid.shape[1]} pixels, {int(solid.sum())} solid")


if __name__ == "__main__":
    main()
