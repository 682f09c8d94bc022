"""Preconditioned conjugate gradients as a lineax solver.

``lineax.CG`` stops on an elementwise test (``|r_i| <= atol + rtol |b_i|``, and the same on the
update of ``y``), which never passes where the right-hand side is zero over part of the domain, as
the divergence of a flow is. This solver stops on the relative residual ``||b - A y||_2 <=
rtol ||b||_2`` that the fluid literature reports, and returns that residual in its stats. Being an
``AbstractLinearSolver``, it gets lineax's implicit differentiation: ``jax.jvp`` and ``jax.grad``
of a solve are further solves, never a derivative of the iterations.
"""

from __future__ import annotations

import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jax import lax

# Safety factor of the attainable-accuracy floor (see _iterate).
ATTAINABLE = 1.0
# How a vmapped solve (jax.jacfwd's tangent solves, a batch of scenes) runs: "sequential" solves
# its members one after another, "batched" runs one loop for all (until the slowest converges),
# "auto" is sequential on the CPU and batched elsewhere. On the 2-core host the flume's pressure
# solve took 1.35 to 1.73 times as long batched for 2 to 8 right-hand sides at 32x16, and 1.5 to
# 2.1 times at 128x64 (benchmarks/gradient_profile.py --cases projection, two runs). With an
# operator per member too the batched loop was 0.8 to 1.13 times as long at 32x16, 1.15 to 1.43
# times at 128x64 (one run): no clear winner there, so one rule for both. Other backends keep the
# batched loop (not measured there).
VMAP_MODES = ("auto", "sequential", "batched")


def _dot(a, b):
    return jnp.vdot(a, b).real


class PCG(lx.AbstractLinearSolver):
    """PCG on a symmetric positive (semi)definite operator whose vectors are single arrays.

    Stops when the true residual ``||b - A y|| <= max(rtol ||b||, atol, 4 eps (anorm ||y|| + ||b||))``.
    Options: ``preconditioner`` (a symmetric positive definite ``lineax`` operator), ``y0`` (a warm
    start), ``atol`` (an absolute floor) and ``anorm`` (a bound on ``||A||``; the last term is the
    accuracy floating point can attain, below which no test can pass). Stats: ``num_steps`` and
    ``residual`` (the true relative residual of the result).
    """

    rtol: float
    max_steps: int
    atol: float = 0.0
    vmap: str = eqx.field(static=True, default="auto")  # one of VMAP_MODES

    def init(self, operator, options):
        if not lx.is_positive_semidefinite(operator):
            raise ValueError("PCG needs an operator tagged lineax.positive_semidefinite_tag")
        return operator

    def compute(self, state, vector, options: dict[str, Any]):
        y0 = options.get("y0", jnp.zeros_like(vector))
        # Every array the iteration reads, the solver's own fields included, is an explicit
        # argument: sequential_vmap may not close over batched values.
        parts = (self, state, options.get("preconditioner"), options.get("atol"), options.get("anorm"))
        dyn, static = eqx.partition(parts, eqx.is_array)
        iterate = functools.partial(_iterate, static)
        if self.vmap == "sequential" or (self.vmap == "auto" and jax.default_backend() == "cpu"):
            iterate = jax.custom_batching.sequential_vmap(iterate)
        y, k, rel, capped = iterate(dyn, vector, y0)
        result = lx.RESULTS.where(capped, lx.RESULTS.max_steps_reached, lx.RESULTS.successful)
        return y, result, {"num_steps": k, "residual": rel}

    def transpose(self, state, options):
        out = {}
        if "preconditioner" in options:
            out["preconditioner"] = options["preconditioner"].transpose()
        return state.transpose(), out

    def conj(self, state, options):
        out = {}
        if "preconditioner" in options:
            out["preconditioner"] = lx.conj(options["preconditioner"])
        return lx.conj(state), out

    def assume_full_rank(self):
        return True


def _iterate(static, dyn, b, y0):
    """PCG from ``y0`` on ``A y = b`` (``PCG.compute``'s loop).

    ``eqx.combine(dyn, static)`` is ``(solver, operator, preconditioner, atol, anorm)``: ``dyn``
    holds their arrays, ``static`` the rest. ``solver.rtol`` is relative to ``||b||``; ``atol``
    (absolute, in the units of ``b``; ``solver.atol`` where None) and ``anorm`` as in ``PCG``.
    Returns ``(y, steps, relative true residual, whether it stopped at max_steps short of the
    tolerance)``.
    """
    solver, operator, precond, atol, anorm = eqx.combine(dyn, static)
    rtol, max_steps = solver.rtol, solver.max_steps
    apply_m = (lambda r: r) if precond is None else precond.mv
    bnorm = jnp.sqrt(_dot(b, b))
    tol = jnp.maximum(rtol * bnorm, solver.atol if atol is None else atol)
    # Attainable accuracy: the computed b - A y carries a roundoff of about eps ||A|| ||y||,
    # so a tolerance below that can never be confirmed (with a warm start ||y|| can dwarf ||b||).
    eps = jnp.finfo(b.dtype).eps

    def threshold(yy):
        if anorm is None:
            return tol
        return jnp.maximum(tol, ATTAINABLE * eps * (anorm * jnp.sqrt(yy) + bnorm))

    def norms(y, r):
        # ||y|| only feeds the attainable-accuracy floor; each is computed once per step and
        # carried to the loop's test.
        return _dot(r, r), (jnp.zeros((), b.dtype) if anorm is None else _dot(y, y))

    r0 = b - operator.mv(y0)
    z0 = apply_m(r0)
    gamma0 = _dot(r0, z0)

    def cond(carry):
        _, _, _, gamma, rr, yy, k = carry
        return (jnp.sqrt(rr) > threshold(yy)) & (k < max_steps) & (gamma > 0)

    def body(carry):
        y, r, p, gamma, _, _, k = carry
        ap = operator.mv(p)
        alpha = gamma / _dot(p, ap)
        y = y + alpha * p
        r = r - alpha * ap
        rr, yy = norms(y, r)
        # The recurrence drifts from the true residual in float32: recompute it every 25
        # steps, and whenever the recurrence claims convergence, so that the stopping test
        # (and the reported residual) is the true one.
        refresh = ((k + 1) % 25 == 0) | (jnp.sqrt(rr) <= threshold(yy))

        def true_residual():
            res = b - operator.mv(y)
            return res, _dot(res, res)

        r, rr = lax.cond(refresh, true_residual, lambda: (r, rr))
        z = apply_m(r)
        gamma_new = _dot(r, z)
        p = z + (gamma_new / gamma) * p
        return y, r, p, gamma_new, rr, yy, k + 1

    carry = (y0, r0, z0, gamma0, *norms(y0, r0), jnp.asarray(0))
    y, _, _, _, _, _, k = lax.while_loop(cond, body, carry)
    y = jnp.where(bnorm > 0, y, jnp.zeros_like(y))
    res = b - operator.mv(y)
    rel = jnp.sqrt(_dot(res, res)) / jnp.where(bnorm > 0, bnorm, 1.0)
    capped = (k >= max_steps) & (jnp.sqrt(_dot(res, res)) > threshold(_dot(y, y)))
    return y, k, rel, capped


def solve_spd(apply, b, *, rtol, max_steps, preconditioner=None, y0=None, atol=None, anorm=None, vmap="auto"):
    """Solve ``A y = b`` for a symmetric positive definite, matrix-free ``apply``.

    Stops at ``||b - A y|| <= max(rtol ||b||, atol, 4 eps (anorm ||y|| + ||b||))`` (L2 norms; ``atol``
    and ``anorm``, a bound on the operator's norm, may be traced).

    Returns ``(y, stats)``: ``num_steps``, ``residual`` (relative) and ``converged`` (False where
    the iteration stopped at ``max_steps`` short of the tolerance; the answer is then returned as it
    stands, never raised on, so a jitted rollout keeps going and the caller decides). The
    preconditioner and warm start shape the iteration only, not the answer, so they are held out of
    differentiation (lineax requires that of its options). ``vmap`` (one of ``VMAP_MODES``) says
    how a vmapped solve runs: its members one after another or in one loop.
    """
    if vmap not in VMAP_MODES:
        raise ValueError(f"solve_spd: vmap must be one of {VMAP_MODES}, got {vmap!r}")
    struct = jax.ShapeDtypeStruct(b.shape, b.dtype)
    tags = (lx.symmetric_tag, lx.positive_semidefinite_tag)
    op = lx.FunctionLinearOperator(apply, struct, tags)
    options = {}
    if preconditioner is not None:
        options["preconditioner"] = lx.FunctionLinearOperator(preconditioner, struct, tags)
    if y0 is not None:
        options["y0"] = y0
    if atol is not None:
        options["atol"] = jnp.asarray(atol, b.dtype)
    if anorm is not None:
        options["anorm"] = jnp.asarray(anorm, b.dtype)
    dyn, static = eqx.partition(options, eqx.is_array)
    options = eqx.combine(lax.stop_gradient(dyn), static)
    sol = lx.linear_solve(op, b, PCG(rtol=rtol, max_steps=max_steps, vmap=vmap), options=options, throw=False)
    stats = dict(sol.stats, converged=sol.result == lx.RESULTS.successful)
    return sol.value, stats
