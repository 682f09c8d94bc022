"""fitting: fit jaxerode's material constants to target shapes with optimistix (a client of
jaxerode: it imports the core, never the reverse).

    Problem(scene, free, targets)   the rollout from the scene's start to the target times
    Target, Camera                  shapes (meshes, arrays) and silhouettes (PNG + camera)
    fit(problem, solver, mode)      optimistix least squares or minimisers, step by step
    profile_intervals(problem, r)   profile-likelihood intervals of a few-constant fit
    Joint([...])                    several experiments sharing the free constants
    simulate_at(scene, values, t)   the bodies at t with given constants (synthetic targets)

See docs/fitting.md.
"""

from .free import FreeParameter, Parameters, available
from .problem import Joint, Problem, Regulariser, fixed_dt, simulate_at
from .solve import SOLVERS, FitError, FitResult, fit, profile_intervals
from .targets import Camera, Target, load_silhouette

__all__ = [
    "SOLVERS",
    "Camera",
    "FitError",
    "FitResult",
    "FreeParameter",
    "Joint",
    "Parameters",
    "Problem",
    "Regulariser",
    "Target",
    "available",
    "fit",
    "fixed_dt",
    "profile_intervals",
    "simulate_at",
    "load_silhouette",
]
