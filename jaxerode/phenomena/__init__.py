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


def check_distance(config, name: str) -> None:
    """Raise ``ValueError`` unless ``distance`` (and ``distance_m``, when set) is positive."""
    if not config.distance > 0:
        raise ValueError(f"{name}.distance must be positive, got {config.distance!r}")
    if config.distance_m is not None and not config.distance_m > 0:
        raise ValueError(f"{name}.distance_m must be positive, got {config.distance_m!r}")
