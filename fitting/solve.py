"""Solve a fitting problem with optimistix, one solver step at a time, so that every iteration
reports its progress and the loss history is kept.

Least squares (residual fits): Levenberg-Marquardt, Gauss-Newton, dogleg, linearised forward
(``mode="fwd"``, one rollout plus one tangent per parameter) or reverse (``mode="bwd"``, one
gradient per residual entry: only for few residuals). Minimisers (scalar loss, maps with many
entries): BFGS, L-BFGS, nonlinear CG, with the gradient in reverse mode by default.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .free import describe
from .problem import Problem

LEAST_SQUARES = ("levenberg_marquardt", "gauss_newton", "dogleg")
MINIMISERS = ("bfgs", "lbfgs", "nonlinear_cg")
SOLVERS = LEAST_SQUARES + MINIMISERS


class FitError(RuntimeError):
    """A fit that could not go on (a NaN in the loss); the message names the parameter values."""


def make_solver(name: str, rtol: float, atol: float):
    """The optimistix solver called ``name`` (one of ``SOLVERS``)."""
    table = {
        "levenberg_marquardt": optx.LevenbergMarquardt,
        "gauss_newton": optx.GaussNewton,
        "dogleg": optx.Dogleg,
        "bfgs": optx.BFGS,
        "lbfgs": optx.LBFGS,
        "nonlinear_cg": optx.NonlinearCG,
    }
    if name not in table:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {name!r}")
    return table[name](rtol=rtol, atol=atol)


@dataclasses.dataclass
class FitResult:
    """What a fit found.

    Attributes:
        values: name -> fitted value in physical units (floats; arrays for maps).
        start: name -> start value.
        units: name -> unit text.
        standard_errors: name -> one standard error (physical units) from the Jacobian at the
            fit, ``s^2 (J^T J)^-1`` with ``s^2 = |r|^2 / (m - n)``, for fits of few constants; None
            for maps or when not computed.
        loss: the final ``0.5 |r|^2``. history: the loss at the start and after every iteration.
        iterations: solver steps taken (rejected trial steps count). accepted: steps accepted.
        converged: whether the solver's tolerance test ended it. reason: why it stopped, in words.
        solver, mode: as asked. wall_s: wall time of the solve (s). theta: the unconstrained
            solution. iou: IoU of each target with the fit (binary silhouettes or insides);
            soft_iou: the same of the soft masks the losses use.
    """

    values: dict
    start: dict
    units: dict
    standard_errors: dict | None
    loss: float
    history: list
    iterations: int
    accepted: int
    converged: bool
    reason: str
    solver: str
    mode: str
    wall_s: float
    theta: np.ndarray
    iou: list = dataclasses.field(default_factory=list)
    soft_iou: list = dataclasses.field(default_factory=list)

    def report(self) -> dict:
        """A JSON-ready dict (maps by their range)."""

        def plain(v):
            return float(v) if np.ndim(v) == 0 else describe(v)

        return {
            "values": {k: plain(v) for k, v in self.values.items()},
            "start": {k: plain(v) for k, v in self.start.items()},
            "units": dict(self.units),
            "standard_errors": None
            if self.standard_errors is None
            else {k: float(v) for k, v in self.standard_errors.items()},
            "loss": self.loss,
            "history": [float(x) for x in self.history],
            "iterations": self.iterations,
            "accepted": self.accepted,
            "converged": self.converged,
            "reason": self.reason,
            "solver": self.solver,
            "mode": self.mode,
            "wall_s": self.wall_s,
            "iou": [float(x) for x in self.iou],
            "soft_iou": [float(x) for x in self.soft_iou],
        }


def _message(result) -> str:
    """optimistix's text for a RESULTS value."""
    try:
        return str(optx.RESULTS._index_to_message[int(result._value)])
    except (AttributeError, KeyError, TypeError, ValueError):
        return str(result)


def _loss_of(state, least_squares: bool):
    info = state.f_info
    if least_squares:
        r = info.residual
        return 0.5 * jnp.sum(r * r)
    return info.f


def _nan_message(problem: Problem, theta, what: str) -> str:
    values = problem.values(np.asarray(theta))
    text = ", ".join(f"{k} = {describe(v)}" for k, v in values.items())
    return f"the {what} is NaN or infinite at {text}; the fit stopped there (try a start closer to the target or smaller steps: a larger dt substep count, or a lower rate constant)"


def standard_errors(problem, theta, residual, jac) -> dict:
    """One standard error per free constant (physical units) from the residual ``r`` and its
    Jacobian ``J`` with respect to ``theta`` at the fit: ``s^2 (J^T J)^-1`` with
    ``s^2 = |r|^2 / (m - n)``, carried to physical units through the transforms (delta method)."""
    r = np.asarray(residual, float)
    jac = np.asarray(jac, float)
    m, n = jac.shape
    s2 = float(r @ r) / max(m - n, 1)
    cov = np.linalg.pinv(jac.T @ jac) * s2
    dx = np.asarray(
        jax.jacfwd(lambda t: jnp.concatenate([jnp.ravel(v) for v in _physical(problem, t)]))(
            jnp.asarray(theta)
        )
    )
    cov_x = dx @ cov @ dx.T
    return {k: float(math.sqrt(max(cov_x[i, i], 0.0))) for i, k in enumerate(problem.parameters.names)}


def _materialised(residuals):
    """``residuals`` (a flat vector of a flat ``theta``) whose JVP builds the whole Jacobian
    (``jax.jacfwd``: one rollout carrying all n tangents) and applies it as a matrix.

    optimistix linearises the residuals with ``jax.linearize`` and then applies the linear map
    twice per step: over the n unit vectors, for the QR solve, and to the step, for the trust
    region's predicted reduction. Each application was a tangent rollout of its own (recomputing
    the checkpointed primal), so a step compiled the rollout's derivative twice. Here the
    linearisation carries ``J`` itself; both applications are matrix products, and so is the
    transpose a dogleg step asks for. The Jacobian is built at every trial point, rejected ones
    included: for maps with many entries and many rejected steps, reverse mode may be cheaper.
    """

    @jax.custom_jvp
    def fn(theta):
        return residuals(theta)

    def with_aux(theta):
        r = residuals(theta)
        return r, r

    @fn.defjvp
    def fn_jvp(primals, tangents):
        (theta,), (dtheta,) = primals, tangents
        jac, r = jax.jacfwd(with_aux, has_aux=True)(theta)
        # full precision where the backend's default would round float32 products (TF32)
        return r, jnp.matmul(jac, dtheta, precision=jax.lax.Precision.HIGHEST)

    return fn


def _physical(problem: Problem, theta):
    return [f.to_physical(t) for f, t in zip(problem.parameters.items, problem.parameters._split(theta))]


def fit(
    problem: Problem,
    solver: str = "levenberg_marquardt",
    mode: str | None = None,
    max_steps: int = 30,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    patience: int = 8,
    theta0=None,
    callback: Callable[[int, float, dict], None] | None = None,
    errors: bool | None = None,
) -> FitResult:
    """Fit ``problem``'s free parameters.

    Args:
        problem: the fit.
        solver: one of ``SOLVERS``.
        mode: ``"fwd"`` or ``"bwd"`` derivatives (default: forward for least squares, reverse for
            minimisers).
        max_steps: most solver steps.
        rtol, atol: optimistix's relative and absolute tolerances on the parameters and loss.
        patience: stop as unable to improve after this many rejected steps in a row.
        theta0: the unconstrained start (default: the free parameters' start values).
        callback: ``callback(iteration, loss, values)`` after every step (progress).
        errors: compute standard errors (default: for least squares with at most 20 entries).

    Raises:
        FitError: the loss became NaN; the message names the parameter values that caused it.
    """
    least_squares = solver in LEAST_SQUARES
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    mode = mode or ("fwd" if least_squares else "bwd")
    if mode not in ("fwd", "bwd"):
        raise ValueError(f"mode must be 'fwd' or 'bwd', got {mode!r}")
    opt = make_solver(solver, rtol, atol)
    options = {"jac": mode} if least_squares else {"autodiff_mode": mode}
    objective = problem.residuals if least_squares else problem.loss
    if least_squares and mode == "fwd":
        objective = _materialised(objective)

    def fn(y, args):
        return objective(y), None

    y = jnp.asarray(problem.theta0() if theta0 is None else theta0, problem.scene.state.pressure.dtype)
    wall0 = time.perf_counter()
    f_struct, aux_struct = jax.eval_shape(fn, y, None)
    tags = frozenset()
    init = eqx.filter_jit(lambda y: opt.init(fn, y, None, options, f_struct, aux_struct, tags))

    @eqx.filter_jit
    def step(y, state):
        y, state, _ = opt.step(fn, y, None, options, state, tags)
        done, result = opt.terminate(fn, y, None, options, state, tags)
        return y, state, done, result, _loss_of(state, least_squares)

    start_loss = float(problem.jitted_loss(y))
    if not math.isfinite(start_loss):
        raise FitError(_nan_message(problem, y, "loss at the start"))
    history = [start_loss]
    state = init(y)
    reason, converged, it = f"reached max_steps = {max_steps}", False, 0
    best_y, best_loss = y, start_loss
    for it in range(1, max_steps + 1):
        y, state, done, result, loss = step(y, state)
        loss = float(loss)
        trial = getattr(state, "y_eval", y)
        if not math.isfinite(loss):
            raise FitError(_nan_message(problem, trial, "loss"))
        history.append(loss)
        if loss < best_loss:
            best_y, best_loss = y, loss
        if callback is not None:
            callback(it, loss, problem.values(np.asarray(y)))
        if bool(done):
            converged = bool(result == optx.RESULTS.successful)
            reason = (
                "converged: the change in the parameters and the loss fell below rtol/atol"
                if converged
                else f"the solver stopped: {_message(result)}"
            )
            break
        since = int(getattr(state, "num_steps_since_acceptance", 0))
        if since >= patience:
            reason = f"cannot improve: {since} trial steps in a row were rejected (the loss did not decrease)"
            break
        if best_loss == 0.0:
            reason, converged = "converged: the loss is zero", True
            break
    if history[-1] >= history[0] * (1.0 - 1e-12) and history[0] > atol:
        converged = False
        reason = (
            "cannot improve: the loss did not decrease from its start "
            f"({history[0]:.6g}; the free parameters may not affect the targets, or the start is "
            "a local minimum)"
        )
    wall = time.perf_counter() - wall0
    y = best_y if best_loss <= float(history[-1]) else y
    accepted = int(getattr(state, "num_accepted_steps", it))
    values = problem.values(np.asarray(y))
    start = problem.values(np.asarray(problem.theta0() if theta0 is None else theta0))
    units = {f.name: f.unit for f in problem.parameters.items}
    if errors is None:
        errors = least_squares and problem.size <= 20 and all(f.shape == () for f in problem.parameters.items)
    se = None
    if errors:
        # the Jacobian the solver linearised at its last accepted point: a matrix already
        # (``_materialised`` forward, ``jax.jacrev`` reverse), so this compiles no derivative
        r, jac = eqx.filter_jit(lambda st: (st.f_info.residual, st.f_info.jac.as_matrix()))(state)
        se = standard_errors(problem, np.asarray(y), r, jac)
    iou, soft = problem.iou(y), problem.iou(y, soft=True)
    return FitResult(
        values,
        start,
        units,
        se,
        best_loss,
        history,
        it,
        accepted,
        converged,
        reason,
        solver,
        mode,
        wall,
        np.asarray(y),
        iou,
        soft,
    )
