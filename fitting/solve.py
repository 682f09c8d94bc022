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
            fit (see ``standard_errors``), for fits of few constants; None for maps, when not
            computed, or when unavailable (``errors_note`` says why).
        loss: the final ``0.5 |r|^2``. history: the loss at the start and after every iteration.
        iterations: solver steps taken (rejected trial steps count). accepted: steps accepted.
        converged: whether the solver's tolerance test ended it. reason: why it stopped, in words.
        solver, mode: as asked. wall_s: wall time of the solve (s). theta: the unconstrained
            solution. iou: IoU of each target with the fit (binary silhouettes or insides);
            soft_iou: the same of the soft masks the losses use.
        errors_note: how the standard errors were found, or why there are none.
        starts: (loss, values) of every screened start, best first.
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
    errors_note: str = ""
    starts: list = dataclasses.field(default_factory=list)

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
            "errors_note": self.errors_note,
            "starts": [
                {"loss": loss, "values": {k: plain(v) for k, v in v.items()}} for loss, v in self.starts
            ],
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
    def fn(theta, args):
        return residuals(theta, args)

    @fn.defjvp
    def fn_jvp(primals, tangents):
        # ``args`` (the steps' schedule, the targets) is data: its tangent is never used
        (theta, args), (dtheta, _) = primals, tangents

        def with_aux(t):
            r = residuals(t, args)
            return r, r

        jac, r = jax.jacfwd(with_aux, has_aux=True)(theta)
        # full precision where the backend's default would round float32 products (TF32)
        return r, jnp.matmul(jac, dtheta, precision=jax.lax.Precision.HIGHEST)

    return fn


def _physical(problem: Problem, theta):
    return [f.to_physical(t) for f, t in zip(problem.parameters.items, problem.parameters._split(theta))]


@dataclasses.dataclass
class Progress:
    """What a fit reports after each solver step (``fit``'s ``callback``).

    Attributes:
        iteration: solver steps so far in this run (from 1). max_steps: the most it takes.
        loss: the loss at the current point (the last accepted one).
        accepted: whether this step was accepted (the loss went down) or rejected (the trust
            region shrinks and the solver tries again from the same point).
        values: name -> physical value at the current point.
        elapsed_s: wall time since the fit began (s); eta_s: at most this much more (s), at the
            mean time per step so far (NaN after the first step, which includes compiling).
        run: which start is being fitted (from 1), of ``runs``.
        replanned: the substep plan changed at this point (see ``Problem.replan``).
    """

    iteration: int
    max_steps: int
    loss: float
    accepted: bool
    values: dict
    elapsed_s: float
    eta_s: float
    run: int = 1
    runs: int = 1
    replanned: bool = False


def _diagnose(problem, theta, residual, jac, start_loss, loss, atol):
    """Why a fit that stopped at ``theta`` may not be a success, from its residual and Jacobian
    (``jac``, m x n, in theta units): a flat region (the targets do not move with the constants),
    a rank-deficient Jacobian, or a constant at the edge of its range. Returns ``(kind, text)``,
    kind one of ``None``, ``"flat"``, ``"degenerate"``, ``"range"``."""
    r = np.asarray(residual, float)
    jac = np.asarray(jac, float)
    names = problem.parameters.names
    values = problem.values(np.asarray(theta))
    big = loss > max(atol, 1e-10 * max(start_loss, 1e-300))
    rnorm = float(np.linalg.norm(r))
    cols = np.linalg.norm(jac, axis=0)
    flat_cols = [n for n, c in zip(names, cols) if not c > 1e-9 * max(rnorm, 1e-12)]
    if big and len(flat_cols) == len(names):
        return "flat", (
            "flat region: the targets do not change with "
            + ", ".join(names)
            + f" at {_values_text(values)} ({_flat_hint(names)}); start elsewhere, let the fit try "
            "more starts (starts=...), or narrow the range"
        )
    outside = _outside_range(problem, theta, r, jac)
    for f in problem.parameters.items:
        side = outside.get(f.name) or f.at_bound(values[f.name])
        if side is not None:
            return "range", (
                f"at the range's {side} bound: {f.name} = {describe(values[f.name])} in the range "
                f"[{f.bounds[0]:g}, {f.bounds[1]:g}]; the best fit may lie outside it: widen the range "
                "if the truth may be there"
            )
    if flat_cols and big:
        return "flat", (
            f"flat region in {', '.join(flat_cols)}: the targets do not change with it at "
            f"{_values_text(values)} ({_flat_hint(flat_cols)}); fix it or start elsewhere"
        )
    sv = np.linalg.svd(jac, compute_uv=False) if jac.size else np.zeros(0)
    if sv.size > 1 and not sv[-1] > 1e-8 * sv[0]:
        return "degenerate", (
            "degenerate: the Jacobian is rank-deficient (singular values "
            + ", ".join(f"{x:.3g}" for x in sv)
            + f"): the targets cannot tell {', '.join(names)} apart at these values"
        )
    return None, ""


def _outside_range(problem, theta, residual, jac, near: float = 0.1) -> dict:
    """The scalar constants whose Gauss-Newton optimum lies beyond an end of their range while
    they sit within ``near`` of that end (in the range's unit interval ``p = sigmoid(theta)``):
    ``{name: "lower" | "upper"}``. A bounded transform approaches its end only as theta grows
    without bound, so the end itself is never reached; the linear model in ``p`` says whether
    the fit is pressing against it."""
    items = problem.parameters.items
    jac = np.asarray(jac, float)
    theta = np.asarray(theta, float).reshape(-1)
    if jac.ndim != 2 or jac.shape[1] != theta.size or not all(f.shape == () for f in items):
        return {}
    p = 1.0 / (1.0 + np.exp(-theta))
    bounded = np.array([f.bounds is not None and f.transform != "linear" for f in items])
    if not bounded.any():
        return {}
    scale = np.where(bounded, np.maximum(p * (1 - p), 1e-300), 1.0)
    step, *_ = np.linalg.lstsq(jac / scale, -np.asarray(residual, float), rcond=None)
    out = {}
    for i, f in enumerate(items):
        if not bounded[i]:
            continue
        if p[i] > 1 - near and p[i] + step[i] > 1:
            out[f.name] = "upper"
        elif p[i] < near and p[i] + step[i] < 0:
            out[f.name] = "lower"
    return out


def _predicted_gain(residual, jac) -> float:
    """The most a Gauss-Newton step can lower ``0.5 |r|^2`` by the linear model:
    ``0.5 |P r|^2`` with ``P`` the projection onto the columns of ``J``."""
    r = np.asarray(residual, float)
    jac = np.asarray(jac, float)
    if not jac.size:
        return 0.0
    step, *_ = np.linalg.lstsq(jac, r, rcond=None)
    fitted = jac @ step
    return 0.5 * float(fitted @ fitted)


def _values_text(values) -> str:
    return ", ".join(f"{k} = {describe(v)}" for k, v in values.items())


def _flat_hint(names) -> str:
    laws = {n.split(".")[-2] if n.startswith("bodies.") else n.split(".")[0] for n in names}
    if "erosion" in laws:
        return "nothing erodes at these constants: the shear stress stays below tau_c"
    if "acid" in laws:
        return "nothing corrodes at these constants: the rate A exp(-B/T) is negligible"
    if laws & {"sediment", "settling"}:
        return "the deposit does not change with these constants"
    return "the shape does not depend on them here"


def standard_errors(problem, theta, residual, jac):
    """One standard error per free constant (physical units) from the residual ``r`` and its
    Jacobian ``J`` with respect to ``theta`` at the fit: ``s^2 (J^T J)^-1`` with
    ``s^2 = |r|^2 / (m - n)`` over the ``m`` residual entries that carry signal (a nonzero
    residual or Jacobian row; cells outside every narrow band carry none), carried to physical
    units through the transforms (delta method). Returns ``(errors, why)``: ``errors`` None, and
    ``why`` the reason, where the Jacobian is rank-deficient or too few entries carry signal."""
    r = np.asarray(residual, float)
    jac = np.asarray(jac, float)
    live = (r != 0) | np.any(jac != 0, axis=1)
    r, jac = r[live], jac[live]
    m, n = jac.shape
    if m <= n:
        return None, f"{m} residual entries carry signal for {n} constants: no error estimate"
    sv = np.linalg.svd(jac, compute_uv=False)
    if not sv[-1] > 1e-8 * max(sv[0], 1e-300):
        return None, "the Jacobian is rank-deficient at the fit: the constants are not determined"
    s2 = float(r @ r) / (m - n)
    cov = np.linalg.inv(jac.T @ jac) * s2
    dx = np.asarray(
        jax.jacfwd(lambda t: jnp.concatenate([jnp.ravel(v) for v in _physical(problem, t)]))(
            jnp.asarray(theta)
        )
    )
    cov_x = dx @ cov @ dx.T
    errors = {k: float(math.sqrt(max(cov_x[i, i], 0.0))) for i, k in enumerate(problem.parameters.names)}
    return errors, f"from {m} residual entries that carry signal (of {len(live)})"


def _residuals_and_jacobian(problem):
    """``(theta, args) -> (r, J)``, jitted once per problem: one forward-mode pass gives both."""
    cache = problem.__dict__.setdefault("_compiled_solver_steps", {})
    if "rj" not in cache:

        def rj(theta, args):
            f = lambda t: (problem.residuals(t, args),) * 2
            jac, r = jax.jacfwd(f, has_aux=True)(theta)
            return r, jac

        cache["rj"] = jax.jit(rj)
    return cache["rj"]


def profile_intervals(
    problem, result: FitResult, level: float = 0.95, rtol: float = 0.02, max_refits: int = 8
) -> tuple[dict | None, str]:
    """Profile-likelihood intervals of a few-constant least-squares fit, in physical units:
    for each constant, the values at which the loss, minimised over the other constants, has
    risen by ``chi2(level, 1) s^2 / 2`` above the fit's (``s^2`` as in :func:`standard_errors`).
    Unlike ``1.96`` standard errors they follow the loss where it is not quadratic (a log
    constant near a threshold), and they end at the range's ends where the loss never rises
    that far. Each point re-fits the other constants by damped Gauss-Newton steps on the
    problem's compiled residuals and Jacobian, with the substep plan found again (outside
    differentiation). ``rtol`` is the endpoints' accuracy relative to the interval's width.

    Returns ``({name: (lo, hi)}, note)``, or ``(None, why)`` where the fit has no usable
    residual (a degenerate Jacobian, too few entries carrying signal, a map)."""
    from scipy.stats import chi2

    items = problem.parameters.items
    if not all(f.shape == () for f in items):
        return None, "profile intervals are for scalar constants, not maps"
    rj = _residuals_and_jacobian(problem)
    theta_fit = np.asarray(result.theta, float)
    dtype = problem.scene.state.pressure.dtype

    def evaluate(theta):
        problem.replan(theta)
        r, jac = rj(jnp.asarray(theta, dtype), problem.args)
        return np.asarray(r, float), np.asarray(jac, float)

    r0, j0 = evaluate(theta_fit)
    live = (r0 != 0) | np.any(j0 != 0, axis=1)
    m, n = int(live.sum()), len(items)
    if m <= n:
        return None, f"{m} residual entries carry signal for {n} constants: no interval"
    sv = np.linalg.svd(j0[live], compute_uv=False)
    if not sv[-1] > 1e-8 * max(sv[0], 1e-300):
        return None, "the Jacobian is rank-deficient at the fit: the constants are not determined"
    s2 = float(r0[live] @ r0[live]) / (m - n)
    best = 0.5 * float(r0 @ r0)
    rise = 0.5 * float(chi2.ppf(level, 1)) * s2
    sigma = np.sqrt(np.diag(np.linalg.inv(j0[live].T @ j0[live])) * s2)

    def profile(i, c, warm):
        """The least loss with theta_i = c, the others from ``warm``: (loss, theta)."""
        theta = np.array(warm, float)
        theta[i] = c
        others = [k for k in range(n) if k != i]
        r, jac = evaluate(theta)
        loss, damping = 0.5 * float(r @ r), 1e-3
        for _ in range(max_refits if others else 0):
            jo = jac[:, others]
            a = jo.T @ jo
            g = jo.T @ r
            step = np.linalg.solve(a + damping * np.diag(np.diag(a) + 1e-300), -g)
            trial = theta.copy()
            trial[others] += step
            rt, jt = evaluate(trial)
            lt = 0.5 * float(rt @ rt)
            if np.isfinite(lt) and lt < loss:
                done = loss - lt <= 1e-10 * max(loss, 1e-300) + 1e-3 * rise
                theta, r, jac, loss, damping = trial, rt, jt, lt, damping / 10
                if done:
                    break
            else:
                damping *= 10
        return loss, theta

    out = {}
    for i, f in enumerate(items):
        ends = []
        for side in (-1.0, 1.0):
            inside, warm = theta_fit[i], theta_fit
            step = side * max(math.sqrt(float(chi2.ppf(level, 1))) * sigma[i], 1e-6)
            outside = None
            for _ in range(8):  # widen until the loss has risen far enough, or the range ends
                c = inside + step
                if abs(c) > 40.0:  # sigmoid/exp saturate: the interval reaches the range's end
                    break
                loss, theta = profile(i, c, warm)
                if np.isfinite(loss) and loss - best < rise:
                    inside, warm, step = c, theta, 2 * step
                else:
                    outside = c
                    break
            if outside is None:
                ends.append(40.0 * side)
                continue
            for _ in range(12):  # bisect in theta to rtol of the interval's half-width
                if abs(outside - inside) <= rtol * abs(inside - theta_fit[i] + (outside - inside)):
                    break
                c = 0.5 * (inside + outside)
                loss, theta = profile(i, c, warm)
                if np.isfinite(loss) and loss - best < rise:
                    inside, warm = c, theta
                else:
                    outside = c
            ends.append(0.5 * (inside + outside))
        lo, hi = (float(f.to_physical(jnp.asarray(e))) for e in ends)
        out[f.name] = (lo, hi)
    problem.replan(theta_fit)
    return out, f"profile likelihood at {level:g}, s^2 from {m} residual entries that carry signal"


def _latin_hypercube(problem, count: int, spread: float, seed: int, theta_start) -> list[np.ndarray]:
    """``count`` starts (thetas) by Latin hypercube sampling of each constant within a factor
    ``spread`` of its value at ``theta_start`` (log-uniform for the log transform), clipped to
    its range."""
    rng = np.random.default_rng(seed)
    items = problem.parameters.items
    start = problem.values(np.asarray(theta_start))
    cols = []
    for f in items:
        u = (rng.permutation(count) + rng.uniform(size=count)) / count
        x0 = float(start[f.name])
        if f.transform == "log":
            x = x0 * np.exp(math.log(spread) * (2 * u - 1))
        elif f.transform == "bounded":
            lo, hi = f.bounds
            x = lo + (hi - lo) * u
        else:
            scale = abs(x0) if x0 else 1.0
            x = x0 + scale * (2 * u - 1) * (spread - 1)
        if f.bounds is not None and f.transform != "linear":
            lo, hi = f.bounds
            width = (math.log(hi / lo) if f.transform == "log" else hi - lo) * 1e-3
            if f.transform == "log":
                x = np.clip(x, lo * math.exp(width), hi * math.exp(-width))
            else:
                x = np.clip(x, lo + width, hi - width)
        cols.append(x)
    return [problem.parameters.theta({f.name: c[i] for f, c in zip(items, cols)}) for i in range(count)]


def _screen(problem, thetas, log) -> list[tuple[float, bool, np.ndarray]]:
    """(loss, flat, theta) of each start, each with its own plan: the starts on slopes first, best
    first, then the flat ones, then NaN. Starts whose losses tie (to 1e-9) at other constants lie
    on one plateau, a flat region (nothing erodes, corrodes or settles there)."""
    losses = []
    for i, theta in enumerate(thetas):
        problem.replan(theta)
        loss = float(problem.jitted_loss(jnp.asarray(theta)))
        losses.append(loss if math.isfinite(loss) else math.inf)
    out = []
    for i, (loss, theta) in enumerate(zip(losses, thetas)):
        ties = sum(abs(loss - other) <= 1e-9 * max(abs(loss), 1e-300) for other in losses)
        flat = math.isfinite(loss) and ties > 1
        if log is not None:
            note = " (flat: tied with other starts)" if flat else ""
            log(
                f"start {i + 1}/{len(thetas)}: loss {loss:.6g}{note} at {_values_text(problem.values(theta))}"
            )
        out.append((loss, flat, np.asarray(theta)))
    return sorted(out, key=lambda x: (not math.isfinite(x[0]), x[1], x[0]))


def fit(
    problem: Problem,
    solver: str = "levenberg_marquardt",
    mode: str | None = None,
    max_steps: int = 30,
    rtol: float | None = None,
    atol: float = 1e-9,
    patience: int = 8,
    theta0=None,
    callback: Callable[[Progress], None] | None = None,
    errors: bool | None = None,
    starts: int | None = None,
    spread: float = 10.0,
    restarts: int = 2,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> FitResult:
    """Fit ``problem``'s free parameters.

    A fit of a few constants first screens ``starts`` starts (the given one and a Latin hypercube
    within a factor ``spread`` of it, each constant within its range): one forward run each,
    with its own substep plan. It fits from the best, and where that run stops without success
    (a flat region, a bound, no progress), or converges at a loss above round-off (``atol``, or
    1e-8 of the best start's: perhaps a local minimum), from the next best, up to ``restarts`` more; the
    result is the run with the lowest loss (converged before not, at equal loss). After
    every accepted step the substep plan is found again (``Problem.replan``). A fit reports
    ``converged`` only where the solver's tolerance test ended it away from a flat region and
    the range's bounds; the reason says which otherwise.

    Args:
        problem: the fit (a ``Problem`` or ``Joint``).
        solver: one of ``SOLVERS``.
        mode: ``"fwd"`` or ``"bwd"`` derivatives (default: forward for least squares, reverse for
            minimisers).
        max_steps: most solver steps per start.
        rtol: optimistix's relative tolerance on the parameters and loss; also, an accepted
            step that moves every unconstrained parameter by at most ``rtol * max(1, |theta|)``
            and the loss by at most ``rtol * loss + atol`` ends the fit as converged. Defaults
            to 1e-6 in float64 and 1e-4 (about the root of the float's resolution, where a
            float32 rollout's loss stops falling) in float32.
        atol: optimistix's absolute tolerance on the parameters and loss (and the ``atol`` of
            the convergence test above).
        patience: stop as unable to improve after this many rejected steps in a row.
        theta0: the unconstrained start (default: the free parameters' start values).
        callback: ``callback(Progress)`` after every step.
        errors: compute standard errors (default: for least squares with at most 20 entries).
        starts: starts to screen (default: 8 for at most 4 scalar constants, else 1: the start).
        spread: the screened starts lie within this factor of the start (log constants).
        restarts: further runs from the next best starts after a run that did not succeed or
            converged above round-off (noisy targets always take them: their loss is never 0).
        seed: the Latin hypercube's random seed.
        log: ``log(text)`` for what the fit is doing between steps (compiling, screening).

    Raises:
        FitError: the loss at the start became NaN; the message names the parameter values.
    """
    least_squares = solver in LEAST_SQUARES
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    mode = mode or ("fwd" if least_squares else "bwd")
    if mode not in ("fwd", "bwd"):
        raise ValueError(f"mode must be 'fwd' or 'bwd', got {mode!r}")
    scalars = all(f.shape == () for f in problem.parameters.items)
    if starts is None:
        starts = 8 if scalars and problem.size <= 4 else 1
    if starts > 1 and not scalars:
        raise ValueError("fit: starts > 1 screens constants, not maps")
    wall0 = time.perf_counter()
    if rtol is None:
        rtol = 1e-6 if problem.scene.state.pressure.dtype == jnp.float64 else 1e-4
    theta_start = np.asarray(problem.theta0() if theta0 is None else theta0, float)
    say = log or (lambda text: None)
    say("compiling the rollout (the first evaluation)...")
    candidates = [theta_start]
    if starts > 1:
        candidates += _latin_hypercube(problem, starts - 1, spread, seed, theta_start)
    ranked = _screen(problem, candidates, say if starts > 1 else None)
    if not math.isfinite(ranked[0][0]):
        raise FitError(_nan_message(problem, theta_start, "loss at every start"))
    runs = [r for r in ranked if math.isfinite(r[0])][: 1 + max(0, int(restarts))]
    best = result = None
    # a loss this far below the best start's is the target met (round-off); above it a
    # converged run may sit in a local minimum, and the next start may find a lower one
    exact = max(_EXACT * ranked[0][0], atol)
    for run_index, (_, _, y0) in enumerate(runs, 1):
        if run_index > 1:
            why = (
                f"converged at loss {best.loss:.3g}, above round-off: it may be a local minimum"
                if best.converged
                else f"did not succeed ({result.reason})"
            )
            say(f"run {run_index - 1} {why}; fitting again from the next best start")
        result = _solve_one(
            problem,
            solver,
            mode,
            least_squares,
            y0,
            max_steps,
            rtol,
            atol,
            patience,
            callback,
            errors,
            wall0,
            run_index,
            len(runs),
            say,
        )
        if best is None or _better(result, best):
            best = result
        if best.converged and best.loss <= exact:
            break
    best.start = problem.values(theta_start)
    best.wall_s = time.perf_counter() - wall0
    best.starts = [(float(loss), problem.values(t)) for loss, _, t in ranked]
    if not np.array_equal(best.theta, problem.theta0()):
        problem.replan(best.theta)
    best.iou, best.soft_iou = problem.iou(best.theta), problem.iou(best.theta, soft=True)
    return best


# See fit: a final loss below this share of the best screened start's (or atol) is taken as exact.
_EXACT = 1e-8


def _better(a: FitResult, b: FitResult) -> bool:
    """Whether run ``a`` beats run ``b``: a clearly lower loss, or about the same loss and
    converged where ``b`` is not."""
    if a.loss < b.loss * (1 - 1e-6):
        return True
    return a.converged and not b.converged and a.loss <= b.loss * (1 + 1e-6)


def _compiled_steps(problem, solver, mode, least_squares, rtol, atol):
    """The solver's jitted ``init`` and ``step`` for ``problem``, made once per problem and
    solver setting: the runs of one fit (and fits of the same problem from other starts) share
    their compilation, the largest part of a small fit's wall time."""
    cache = problem.__dict__.setdefault("_compiled_solver_steps", {})
    key = (solver, mode, float(rtol), float(atol))
    if key in cache:
        return cache[key]
    opt = make_solver(solver, rtol, atol)
    options = {"jac": mode} if least_squares else {"autodiff_mode": mode}
    objective = problem.residuals if least_squares else problem.loss
    if least_squares and mode == "fwd":
        objective = _materialised(objective)

    def fn(y, args):
        return objective(y, args), None

    tags = frozenset()

    @eqx.filter_jit
    def init(y, args):
        f_struct, aux_struct = jax.eval_shape(fn, y, args)
        return opt.init(fn, y, args, options, f_struct, aux_struct, tags)

    @eqx.filter_jit
    def step(y, state, args):
        y, state, _ = opt.step(fn, y, args, options, state, tags)
        done, result = opt.terminate(fn, y, args, options, state, tags)
        return y, state, done, result, _loss_of(state, least_squares)

    cache[key] = (init, step)
    return init, step


def _solve_one(
    problem,
    solver,
    mode,
    least_squares,
    y,
    max_steps,
    rtol,
    atol,
    patience,
    callback,
    errors,
    wall0,
    run_index,
    runs,
    say,
):
    problem.replan(y)
    args = problem.args
    y = jnp.asarray(y, problem.scene.state.pressure.dtype)
    init, step = _compiled_steps(problem, solver, mode, least_squares, rtol, atol)
    start_loss = float(problem.jitted_loss(y))
    if not math.isfinite(start_loss):
        raise FitError(_nan_message(problem, y, "loss at the start"))
    history = [start_loss]
    state = init(y, args)
    reason, converged, it = f"reached max_steps = {max_steps}", False, 0
    best_y, best_loss = y, start_loss
    accepted_before = 0
    last_y, last_loss = np.asarray(y), start_loss
    say(f"compiling the solver step (the rollout's derivative){'' if run_index == 1 else ' if needed'}...")
    t_first = None
    for it in range(1, max_steps + 1):
        y, state, done, result, loss = step(y, state, args)
        loss = float(loss)
        if t_first is None:
            t_first = time.perf_counter()
        accepted_now = int(getattr(state, "num_accepted_steps", it))
        accepted = accepted_now > accepted_before
        accepted_before = accepted_now
        if not math.isfinite(loss):
            trial = getattr(state, "y_eval", y)
            raise FitError(_nan_message(problem, trial, "loss"))
        history.append(loss)
        if loss < best_loss:
            best_y, best_loss = y, loss
        replanned = False
        settled = False
        if accepted:
            # optimistix scales a parameter's tolerance by |theta|, but theta is dimensionless
            # with unit scale and 0 at the middle of a range (tau_c = 1 Pa): there the test
            # asked for |d theta| <= atol, which float32 never reaches, and a fit took steps to
            # max_steps. Here a change of rtol in theta counts as converged wherever theta is.
            step_y = np.asarray(y) - last_y
            scale_y = np.maximum(1.0, np.abs(np.asarray(y)))
            # (the solver's first step counts as accepted without moving: not a step)
            moved = bool(np.any(step_y != 0))
            settled = moved and bool(np.all(np.abs(step_y) <= rtol * scale_y))
            settled = settled and abs(last_loss - loss) <= rtol * loss + atol
            last_y, last_loss = np.asarray(y), loss
        if accepted and not bool(done) and not settled:
            # the substeps a run would take at the new constants (outside differentiation)
            replanned = problem.replan(np.asarray(y))
            args = problem.args
        if callback is not None:
            elapsed = time.perf_counter() - wall0
            # the first step includes its compilation: the time per step counts from its end
            per = (time.perf_counter() - t_first) / (it - 1) if it > 1 else math.nan
            callback(
                Progress(
                    it,
                    max_steps,
                    loss,
                    accepted,
                    problem.values(np.asarray(y)),
                    elapsed,
                    per * (max_steps - it),
                    run_index,
                    runs,
                    replanned,
                )
            )
        if settled and not bool(done):
            converged = True
            reason = "converged: the change in the parameters and the loss fell below rtol/atol"
            break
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
    y = best_y if best_loss <= float(history[-1]) else y
    accepted = int(getattr(state, "num_accepted_steps", it))
    if least_squares:
        r, jac = eqx.filter_jit(lambda st: (st.f_info.residual, st.f_info.jac.as_matrix()))(state)
        if not converged and reason.startswith(("cannot improve: ", "reached max_steps")):
            gain = _predicted_gain(r, jac)
            if gain <= max(rtol * best_loss, atol) and best_loss < history[0]:
                converged = True
                reason = (
                    f"converged: a stationary point (no step can lower the loss {best_loss:.3g} by more "
                    f"than {gain:.2g}, by the Gauss-Newton model)"
                )
    values = problem.values(np.asarray(y))
    units = {f.name: f.unit for f in problem.parameters.items}
    if errors is None:
        errors = least_squares and problem.size <= 20 and all(f.shape == () for f in problem.parameters.items)
    se, se_note = None, "not computed"
    if least_squares:
        # the Jacobian the solver linearised at its last accepted point (above): a matrix
        # already (``_materialised`` forward, ``jax.jacrev`` reverse), so this compiles no derivative
        kind, why = _diagnose(problem, y, r, jac, history[0], best_loss, atol)
        if kind is not None:
            converged, reason = False, why
        if errors:
            se, se_note = standard_errors(problem, np.asarray(y), r, jac)
            if kind in ("flat", "degenerate"):
                se, se_note = None, f"unavailable: {why}"
    return FitResult(
        values,
        {},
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
        time.perf_counter() - wall0,
        np.asarray(y),
        errors_note=se_note,
    )
