"""What the fitting examples share: float64, the output folder, pictures (no matplotlib: numpy +
scikit-image only), the report, and synthetic targets simulated at known values."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np
import skimage.draw
import skimage.io

# the examples run from anywhere in the checkout: the repository root holds the ``fitting`` package
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from fitting import losses
from fitting.problem import simulate_at
from fitting.targets import Target


def arguments(name: str, doc: str, **extra) -> argparse.Namespace:
    """``--out`` (default ``out/fitting/<name>``), ``--max-steps`` and any ``extra`` options."""
    ap = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    ap.add_argument("--out", default=os.path.join("out", "fitting", name), help="output folder")
    for flag, (default, help_) in extra.items():
        ap.add_argument("--" + flag.replace("_", "-"), type=type(default), default=default, help=help_)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    return args


def progress(p) -> None:
    """A fit callback printing one line per iteration (``p`` a ``fitting.solve.Progress``)."""
    text = ", ".join(f"{k} = {float(v):.6g}" for k, v in p.values.items() if np.ndim(v) == 0)
    mark = "accepted" if p.accepted else "rejected"
    print(
        f"  iteration {p.iteration:3d}: loss {p.loss:.4e} {mark}  {text}  ({p.elapsed_s:.0f} s)", flush=True
    )


def synthetic_sdf(scene, truth: dict, time_s: float) -> Target:
    """The body's signed distance at ``time_s`` simulated with the free parameters at ``truth``."""
    return Target(time_s, 0, "sdf", np.asarray(simulate_at(scene, truth, time_s).phi[0]))


def body_mask(phi) -> np.ndarray:
    """A body-grid level set ``phi[x, y]`` as an image mask (rows = y, top row = largest y)."""
    return (np.asarray(phi).T[::-1] < 0).astype(float)


def outline(mask) -> np.ndarray:
    """The boundary pixels of a binary mask (4-neighbour test)."""
    m = np.asarray(mask) > 0.5
    p = np.pad(m, 1, mode="edge")
    inner = p[1:-1, 1:-1] & p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return m & ~inner


def overlay(path, target, fit, start=None, zoom: int = 8) -> None:
    """An RGB picture: the target's solid in red, the fit's solid in green (yellow where both
    agree), the start shape's outline in blue; each pixel ``zoom`` times larger."""
    t = np.clip(np.asarray(target, float), 0, 1)
    f = np.clip(np.asarray(fit, float), 0, 1)
    rgb = np.stack([t, f, np.zeros_like(t)], -1) * 0.85
    if start is not None:
        edge = outline(start)
        rgb[edge] = (0.2, 0.3, 1.0)
    img = np.kron(rgb, np.ones((zoom, zoom, 1)))
    skimage.io.imsave(path, (255 * np.clip(img, 0, 1)).astype(np.uint8), check_contrast=False)


def loss_curve(path, history, size=(240, 360)) -> None:
    """log10(loss) against iteration as black line segments on a white canvas, grey axes at the
    left and bottom (the y range is the history's own, min to max)."""
    rows, cols = size
    img = np.full((rows, cols, 3), 255, np.uint8)
    y = np.log10(np.maximum(np.asarray(history, float), 1e-300))
    lo, hi = float(y.min()), float(y.max())
    if hi - lo < 1e-12:
        hi = lo + 1.0
    m = 20
    n = max(len(y) - 1, 1)
    px = [m + round(i * (cols - 2 * m) / n) for i in range(len(y))]
    py = [m + round((hi - v) * (rows - 2 * m) / (hi - lo)) for v in y]
    for r, c in (skimage.draw.line(rows - m, m, rows - m, cols - m), skimage.draw.line(m, m, rows - m, m)):
        img[r, c] = 150
    # decade ticks on the y axis
    for d in range(int(np.ceil(lo)), int(np.floor(hi)) + 1):
        r = m + round((hi - d) * (rows - 2 * m) / (hi - lo))
        img[r, m - 6 : m] = 100
    for i in range(len(y) - 1):
        r, c = skimage.draw.line(py[i], px[i], py[i + 1], px[i + 1])
        img[r, c] = 0
    for r0, c0 in zip(py, px):
        r, c = skimage.draw.disk((r0, c0), 2.5, shape=img.shape[:2])
        img[r, c] = (200, 30, 30)
    skimage.io.imsave(path, img, check_contrast=False)


def write_report(out, result, truth: dict | None, extra: dict | None = None) -> dict:
    """``report.json``: ``FitResult.report()`` plus the truth, relative errors and ``extra``."""
    rep = result.report()
    if truth is not None:
        rep["truth"] = {k: float(v) for k, v in truth.items()}
        rep["rel_err"] = {k: abs(float(result.values[k]) / float(v) - 1) for k, v in truth.items()}
    rep.update(extra or {})
    with open(os.path.join(out, "report.json"), "w") as f:
        json.dump(rep, f, indent=2)
    return rep


def print_recovery(result, truth: dict) -> float:
    """Fitted vs true value of each constant; returns the largest relative error."""
    worst = 0.0
    for k, v in truth.items():
        got, start = float(result.values[k]), float(result.start[k])
        err = abs(got / v - 1)
        worst = max(worst, err)
        se = (result.standard_errors or {}).get(k)
        se_text = f" +- {se:.3g}" if se is not None else ""
        print(f"{k:>18}: start {start:.6g}  fit {got:.6g}{se_text}  truth {v:.6g}  rel. error {err:.2e}")
    print(f"iterations {result.iterations}, {result.reason}; solve {result.wall_s:.1f} s")
    return worst


class Clock:
    """Wall time since construction, for the printed totals (compile included)."""

    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0


def body_overlay(path, target_phi, fit_phi, start_phi, zoom: int = 8) -> None:
    """:func:`overlay` of three body-grid level sets, each upsampled ``zoom`` times (bilinear) before
    its zero level is taken, so that sub-cell differences show."""
    import skimage.transform

    def up(phi):
        img = np.asarray(phi, float).T[::-1]
        big = skimage.transform.resize(img, (img.shape[0] * zoom, img.shape[1] * zoom), order=1, mode="edge")
        return (big < 0).astype(float)

    overlay(path, up(target_phi), up(fit_phi), up(start_phi), zoom=1)


__all__ = [
    "arguments",
    "progress",
    "synthetic_sdf",
    "body_mask",
    "overlay",
    "body_overlay",
    "loss_curve",
    "write_report",
    "print_recovery",
    "Clock",
    "losses",
]
