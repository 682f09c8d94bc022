"""The laws of paper section 5 that turn flow and chemistry into surface speeds of the bodies."""

from __future__ import annotations


def sampling_length(config, grid) -> float:
    """The distance ``l`` (world length) outside a surface where a law samples the fluid.

    ``config.distance_m`` (world length) when set, else ``config.distance`` fluid cells of
    ``grid``. A length in world units keeps the law the same on a finer grid; the paper's one fluid
    cell does not (the sampled point moves closer to the wall as the grid is refined).
    """
    if getattr(config, "distance_m", None) is not None:
        return float(config.distance_m)
    return config.distance * grid.min_spacing
