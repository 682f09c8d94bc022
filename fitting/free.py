"""Free parameters named by their scene path, with ranges and transforms that keep them valid.

A free parameter is a constant (or a whole map) of ``jaxerode.Params`` picked by the key
path a user writes in a scene file: ``bodies.rock.erosion.k``, ``acid.B``, ``sediment.radius``,
``bodies.rock.erosion.tau_c_map``. The optimiser works on an unconstrained vector ``theta``; each
parameter maps its slice of ``theta`` to physical units through its transform:

* ``log`` (the default for positive constants): within a range ``[lo, hi]``,
  ``log x = log lo + (log hi - log lo) sigmoid(theta)``, so that no step leaves the range and
  steps are relative changes whatever the units; without a range ``x = exp(theta)``;
* ``bounded``: ``x = lo + (hi - lo) sigmoid(theta)`` for a constant between two bounds;
* ``linear``: ``x = x0 + scale theta`` (``scale = |x0|`` or 1, ``x0`` the start), for constants
  of either sign.

The start is a value of ``theta`` (``Parameters.theta()``), not a constant of the transform, so
fits from other starts share one compiled program. Every positive constant has a default range
(:func:`default_range`, SI units: wide physical limits, not a guess at the answer); a start
outside it widens it to a factor of 1000 around the start, for scenes in other units. The
``bounds`` of a free parameter's spec, or the command line's ``--range NAME=LO:HI``, set others.
A fit whose answer lies at the edge of its range says so instead of claiming convergence.

A shorthand without ``bodies.<name>.`` (``erosion.k``, ``acid.A``) sets the constant of every body
that has the law, as one shared value. ``settling.*`` is another name for ``sediment.*``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxerode import laws
from jaxerode import scene as sc
from jaxerode._phenomena import acid as acid_law
from jaxerode._phenomena import sediment as sediment_law
from jaxerode import Params
from jaxerode import rigid as rigid_mod
from jaxerode._world import FIELD_CONSTANTS, FLUID_CONSTANTS

TRANSFORMS = ("log", "bounded", "linear")


def _spec(c) -> tuple:
    """(default transform, default range (SI), unit text) of a declared constant."""
    return (c.transform, c.fit_range, c.unit)


# The built-in per-body laws, whose constants live in Params.<law> (a registered law's in Params.laws).
_BUILT_IN_BODY_LAWS = ("erosion", "acid")
# Fit-only entries beside the declared constants (jaxerode._settings.Constant, in each law's module).
_EXTRA = {
    "erosion": {
        # Unbounded by default: in 60 L-BFGS steps a range (1e-4..1e4 or 1e-2..1e3 Pa) lowered the
        # synthetic-map test's IoU (tests/test_fitting.py) from 0.95 to 0.85-0.87, though 1e-2..1e3
        # raised a drawn target's (tests/data/art_bite_downstream.png) from 0.941 to 0.960; art
        # direction passes that range itself (examples/fitting/art_direct.py).
        "tau_c_map": ("log", None, "stress, per body cell"),
    },
}
# A start outside a default range widens it to this factor either side of the start.
_WIDEN = 1e3


def _law_constants(law: str) -> dict | None:
    """(transform, range, unit) of each per-body constant of ``law``, from the constants it
    declares (:mod:`jaxerode.laws`, built-in or registered); None for no such law."""
    cls = laws.law_class(law)
    if cls is None or not cls.constants:
        return None
    return {**{k: _spec(c) for k, c in cls.constants.items()}, **_EXTRA.get(law, {})}


def default_range(name: str):
    """The default range ``(lo, hi)`` (SI units) of the free parameter ``name``, or None."""
    return _defaults(name.strip().split("."))[1]


def _defaults(parts):
    """(transform, range, unit) of a free-parameter name split at its dots."""
    if parts and parts[0] == "settling":
        parts = ["sediment"] + parts[1:]
    if len(parts) == 4 and parts[0] == "bodies" and _law_constants(parts[2]):
        return _law_constants(parts[2])[parts[3]]
    if len(parts) == 2 and parts[1] in (_law_constants(parts[0]) or {}):
        return _law_constants(parts[0])[parts[1]]
    if len(parts) == 2 and parts[0] == "acid":
        return _spec(acid_law.CONSTANTS[parts[1]])
    if len(parts) == 2 and parts[0] == "sediment":
        return _spec(sediment_law.CONSTANTS[parts[1]])
    if len(parts) == 2 and parts[0] == "rigid":
        return _spec(rigid_mod.CONSTANTS[parts[1]])
    if parts[0] == "bodies" and parts[-1] == "speed":
        return ("linear", None, "length/time")
    if parts[0] == "fields":
        return _spec(FIELD_CONSTANTS["kappa"])
    return _spec(FLUID_CONSTANTS[parts[1]])


@dataclasses.dataclass(frozen=True)
class FreeParameter:
    """One free parameter: where it lives in ``Params``, its start value and its transform.

    Attributes:
        name: the scene path (``bodies.rock.erosion.k``).
        size: how many entries of ``theta`` it takes (1, or the cells of a map).
        shape: the shape of its physical value (``()`` or the body grid's shape).
        start: its start value in physical units (numpy).
        transform: ``"log"``, ``"bounded"`` or ``"linear"``.
        bounds: the range ``(lo, hi)`` (physical units) of ``"log"`` (None: unbounded) and
            ``"bounded"``.
        unit: the physical unit, for reports.
        get: ``Params -> value`` (its current value, physical units).
        put: ``(Params, value) -> Params``.
        mask: for maps, the cells that are free (protected cells stay as they are), else None.
    """

    name: str
    size: int
    shape: tuple[int, ...]
    start: np.ndarray
    transform: str
    bounds: tuple[float, float] | None
    unit: str
    get: Callable
    put: Callable
    mask: np.ndarray | None = None

    def _unit_interval(self, x, log):
        """Where ``x`` lies in the range, in [0, 1] (of ``log x`` for the log transform)."""
        lo, hi = self.bounds
        if log:
            return (np.log(x) - math.log(lo)) / (math.log(hi) - math.log(lo))
        return (x - lo) / (hi - lo)

    def to_physical(self, theta):
        """Physical value (units of ``unit``) from this parameter's slice of ``theta``. Only the
        linear transform reads the start value, so that fits of the same problem from other
        starts share one compiled program."""
        theta = jnp.reshape(theta, self.shape)
        if self.transform == "log" and self.bounds is None:
            return jnp.exp(theta)
        if self.transform in ("log", "bounded"):
            lo, hi = self.bounds
            p = jax.nn.sigmoid(theta)
            if self.transform == "log":
                return jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * p)
            return lo + (hi - lo) * p
        x0 = jnp.asarray(self.start, theta.dtype)
        scale = jnp.where(jnp.abs(x0) > 0, jnp.abs(x0), 1.0)
        return x0 + scale * theta

    def to_theta_traced(self, x):
        """The slice of ``theta`` (shaped like ``x``) that gives the physical ``x``: the inverse of
        ``to_physical``, traceable (values outside the range give infinities or NaN)."""
        if self.transform == "log" and self.bounds is None:
            return jnp.log(x)
        if self.transform in ("log", "bounded"):
            lo, hi = self.bounds
            if self.transform == "log":
                q = (jnp.log(x) - math.log(lo)) / (math.log(hi) - math.log(lo))
            else:
                q = (x - lo) / (hi - lo)
            return jnp.log(q / (1 - q))
        x0 = jnp.asarray(self.start, x.dtype)
        scale = jnp.where(jnp.abs(x0) > 0, jnp.abs(x0), 1.0)
        return (x - x0) / scale

    def to_theta(self, value) -> np.ndarray:
        """The slice of ``theta`` (flat numpy) that gives the physical ``value``."""
        x = np.broadcast_to(np.asarray(value, float), self.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.transform == "log" and self.bounds is None:
                t = np.log(x)
            elif self.transform in ("log", "bounded"):
                p = self._unit_interval(x, self.transform == "log")
                t = np.log(p / (1 - p))
            else:
                x0 = np.asarray(self.start, float)
                scale = np.where(np.abs(x0) > 0, np.abs(x0), 1.0)
                t = (x - x0) / scale
        if not np.all(np.isfinite(t)):
            where = f" range {self.bounds!r} of its" if self.bounds else " its"
            raise ValueError(
                f"free parameter {self.name}: {value!r} is outside the{where} {self.transform} transform"
            )
        return t.reshape(-1)

    def at_bound(self, value, tol: float = 1e-3) -> str | None:
        """``"lower"`` or ``"upper"`` where ``value`` (physical) lies within ``tol`` of the range's
        width (in log for the log transform) of that end of its range, else None."""
        if self.bounds is None or self.transform == "linear":
            return None
        p = self._unit_interval(np.asarray(value, float), self.transform == "log")
        if np.any(p <= tol):
            return "lower"
        if np.any(p >= 1 - tol):
            return "upper"
        return None


def _check_start(name, start, transform, bounds):
    x = np.asarray(start, float)
    if not np.all(np.isfinite(x)):
        raise ValueError(f"free parameter {name}: the start value {start!r} is not finite")
    if transform == "log" and np.any(x <= 0):
        bad = float(x.reshape(-1)[np.argmin(x.reshape(-1))])
        raise ValueError(
            f"free parameter {name}: the log transform needs a positive start value, got {bad:g} "
            "(give a start value, or transform 'linear')"
        )
    if transform == "bounded":
        lo, hi = bounds
        if not lo < hi or np.any(x < lo) or np.any(x > hi):
            raise ValueError(
                f"free parameter {name}: the start value {start!r} is outside the bounds {bounds!r}"
            )


def _slots(scene: sc.Scene, law: str) -> list[tuple[str, int]]:
    """(name, slot) of the bodies that have ``law`` (``erosion``, ``acid`` or a registered law)."""
    if law in _BUILT_IN_BODY_LAWS:
        flag = {"erosion": "erodes", "acid": "reacts"}[law]
        return [(b.name, b.slot) for b in scene.bodies if getattr(b, flag)]
    return [(b.name, b.slot) for b in scene.bodies if law in b.laws]


def _body_laws(scene: sc.Scene) -> list[str]:
    """The per-body laws of ``scene`` with constants: erosion, acid and its registered laws."""
    return [law for law in _BUILT_IN_BODY_LAWS if getattr(scene.params, law) is not None] + [
        law.name for law in scene.config.laws
    ]


def available(scene: sc.Scene) -> list[str]:
    """Every free-parameter name the scene has, in a stable order."""
    p = scene.params
    names = []
    for law in _body_laws(scene):
        bodies = _slots(scene, law)
        if not bodies:
            continue
        consts = list(_law_constants(law))
        names += [f"{law}.{c}" for c in consts if not (c == "tau_c_map" and len(bodies) > 1)]
        for name, _ in bodies:
            names += [f"bodies.{name}.{law}.{c}" for c in consts]
        if law == "acid":
            names += [f"acid.{c}" for c in acid_law.CONSTANTS]
    if p.sediment is not None:
        names += [f"sediment.{c}" for c in sediment_law.CONSTANTS]
    if p.rigid is not None:
        names += [f"rigid.{c}" for c in rigid_mod.CONSTANTS]
    if p.body_speed is not None:
        names += [f"bodies.{b.name}.speed" for b in scene.bodies]
    names += [f"fields.{f}.kappa" for f in p.kappa]
    names += ["fluid.viscosity", "fluid.buoyancy_density", "fluid.buoyancy_temperature"]
    return names


def _set_per_body(get_all, slots, shape):
    """get/put for a constant shared by the bodies in ``slots`` (``(capacity,)`` or maps)."""
    idx = np.asarray(slots)

    def get(params):
        return get_all(params)[idx[0]]

    def put(params, value):
        arr = get_all(params)
        v = jnp.broadcast_to(jnp.asarray(value, arr.dtype), (len(idx),) + shape)
        return eqx.tree_at(get_all, params, arr.at[idx].set(v))

    return get, put


def canonical(name: str) -> str:
    """The scene path a free parameter's ``name`` stands for (``settling.*`` is ``sediment.*``)."""
    parts = name.strip().split(".")
    if parts and parts[0] == "settling":
        parts = ["sediment"] + parts[1:]
    return ".".join(parts)


def resolve(
    scene: sc.Scene, name: str, start=None, transform: str | None = None, bounds=None
) -> FreeParameter:
    """The FreeParameter that ``name`` (a scene path) picks in ``scene``, starting at ``start``
    (physical units; default: the scene's value). Unknown names get an error listing the names the
    scene has."""
    parts = name.strip().split(".")
    if parts and parts[0] == "settling":
        parts = ["sediment"] + parts[1:]
    p = scene.params
    have = available(scene)
    canonical = ".".join(parts)

    def unknown(why=""):
        listing = ", ".join(have) if have else "none"
        raise ValueError(
            f"free parameter {name!r}: the scene {scene.name!r} has no such constant{why}; it has: {listing}"
        )

    if canonical not in have:
        unknown()
    shape: tuple[int, ...] = ()
    mask = None
    if len(parts) == 2 and parts[0] in _body_laws(scene) and parts[1] in _law_constants(parts[0]):
        law, const = parts
        slots = [s for _, s in _slots(scene, law)]
    elif parts[0] == "bodies" and len(parts) == 4:
        _, body, law, const = parts
        slots = [s for n, s in _slots(scene, law) if n == body]
    else:
        law = const = None
    if law is not None:
        default_transform, default_bounds, unit = _law_constants(law)[const]
        field = "tau_c" if const == "tau_c_map" else const
        if law in _BUILT_IN_BODY_LAWS:
            get_all = lambda q, law=law, field=field: getattr(getattr(q, law), field)
        else:
            get_all = lambda q, law=law, field=field: q.laws[law][field]
        arr = np.asarray(get_all(p))
        if const == "tau_c":
            # one stress over the body's free cells; protected cells keep their huge value
            region = arr[slots[0]] < 0.5 * sc.PROTECTED_TAU_C
            get_map, put_map = _set_per_body(get_all, slots, arr.shape[1:])

            def get(q, region=region, get_map=get_map):
                m = get_map(q)
                return jnp.sum(jnp.where(region, m, 0.0)) / max(int(region.sum()), 1)

            def put(q, value, region=region, get_map=get_map, put_map=put_map):
                m = get_map(q)
                return put_map(q, jnp.where(region, jnp.asarray(value, m.dtype), m))

            current = float(arr[slots[0]][region].mean()) if region.any() else 0.0
        elif const == "tau_c_map":
            shape = arr.shape[1:]
            mask = arr[slots[0]] < 0.5 * sc.PROTECTED_TAU_C
            get, put = _set_per_body(get_all, slots, shape)
            current = np.where(mask, arr[slots[0]], 1.0)
        else:
            get, put = _set_per_body(get_all, slots, ())
            current = float(arr[slots[0]])
    elif parts[0] == "acid":
        default_transform, default_bounds, unit = _spec(acid_law.CONSTANTS[parts[1]])
        getter = lambda q, c=parts[1]: getattr(q.acid, c)
        get, put = getter, lambda q, v, g=getter: eqx.tree_at(g, q, jnp.asarray(v, g(q).dtype))
        current = float(getter(p))
    elif parts[0] == "sediment":
        default_transform, default_bounds, unit = _spec(sediment_law.CONSTANTS[parts[1]])
        getter = lambda q, c=parts[1]: getattr(q.sediment, c)
        get, put = getter, lambda q, v, g=getter: eqx.tree_at(g, q, jnp.asarray(v, g(q).dtype))
        current = float(getter(p))
    elif parts[0] == "rigid":
        default_transform, default_bounds, unit = _spec(rigid_mod.CONSTANTS[parts[1]])
        getter = lambda q, c=parts[1]: getattr(q.rigid, c)
        get, put = getter, lambda q, v, g=getter: eqx.tree_at(g, q, jnp.asarray(v, g(q).dtype))
        current = float(getter(p))
    elif parts[0] == "bodies" and parts[-1] == "speed":
        slot = next(b.slot for b in scene.bodies if b.name == parts[1])
        default_transform, default_bounds, unit = "linear", None, "length/time"
        get, put = _set_per_body(lambda q: q.body_speed, [slot], ())
        current = float(np.asarray(p.body_speed)[slot])
    elif parts[0] == "fields":
        field = parts[1]
        default_transform, default_bounds, unit = _spec(FIELD_CONSTANTS["kappa"])

        def get(q, f=field):
            return q.kappa[f]

        def put(q, v, f=field):
            return eqx.tree_at(lambda r: r.kappa[f], q, jnp.asarray(v, q.kappa[f].dtype))

        current = float(p.kappa[field])
    else:  # fluid.*
        attr = parts[1]
        default_transform, default_bounds, unit = _spec(FLUID_CONSTANTS[attr])
        get = lambda q, a=attr: getattr(q, a)
        put = lambda q, v, a=attr: eqx.tree_at(
            lambda r: getattr(r, a), q, jnp.asarray(v, getattr(q, a).dtype)
        )
        current = float(getattr(p, attr))
    transform = transform or default_transform
    if transform not in TRANSFORMS:
        raise ValueError(
            f"free parameter {name}: transform must be one of {', '.join(TRANSFORMS)}, got {transform!r}"
        )
    x0 = np.broadcast_to(np.asarray(current if start is None else start, float), shape).copy()
    given = bounds is not None
    if given:
        try:
            bounds = tuple(float(b) for b in bounds)
        except (TypeError, ValueError):
            raise ValueError(
                f"free parameter {name}: the range must be two numbers lo, hi, got {bounds!r}"
            ) from None
        if (
            len(bounds) != 2
            or not (math.isfinite(bounds[0]) and math.isfinite(bounds[1]))
            or not bounds[0] < bounds[1]
        ):
            raise ValueError(
                f"free parameter {name}: the range must be two finite numbers lo < hi, got {bounds!r}"
            )
    elif transform == default_transform:
        bounds = default_bounds
    if transform == "linear":
        bounds = None
    if transform == "bounded" and bounds is None:
        raise ValueError(f"free parameter {name}: the bounded transform needs a range (lo, hi)")
    if transform == "log" and bounds is not None and bounds[0] <= 0:
        raise ValueError(f"free parameter {name}: the log transform needs a positive range, got {bounds!r}")
    _check_start(canonical, x0, transform, None if transform == "log" else bounds)
    if transform == "log" and bounds is not None:
        lo, hi = float(np.min(x0)), float(np.max(x0))
        if not given and (lo <= bounds[0] or hi >= bounds[1]):
            # another system of units: a range of its own around the start
            bounds = (min(bounds[0], lo / _WIDEN), max(bounds[1], hi * _WIDEN))
        elif lo <= bounds[0] or hi >= bounds[1]:
            raise ValueError(
                f"free parameter {name}: the start value {describe(x0)} is not inside the range {bounds!r}"
            )
    size = int(np.prod(shape)) if shape else 1
    return FreeParameter(canonical, size, shape, x0, transform, bounds, unit, get, put, mask)


@dataclasses.dataclass(frozen=True)
class Parameters:
    """The free parameters of a fit, as one flat ``theta``."""

    items: tuple[FreeParameter, ...]

    @property
    def size(self) -> int:
        return sum(f.size for f in self.items)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.items)

    def _split(self, theta):
        out, i = [], 0
        for f in self.items:
            out.append(theta[i : i + f.size])
            i += f.size
        return out

    def apply(self, params: Params, theta) -> Params:
        """``params`` with every free parameter set from ``theta``."""
        for f, t in zip(self.items, self._split(theta)):
            value = f.to_physical(t)
            if f.mask is not None:
                value = jnp.where(jnp.asarray(f.mask), value, f.get(params))
            params = f.put(params, value)
        return params

    def physical(self, theta) -> dict[str, np.ndarray | float]:
        """Name -> physical value (floats for constants, arrays for maps)."""
        out = {}
        for f, t in zip(self.items, self._split(np.asarray(theta, float))):
            v = np.asarray(f.to_physical(jnp.asarray(t)), float)
            out[f.name] = float(v) if v.shape == () else v
        return out

    def theta(self, values: dict | None = None) -> np.ndarray:
        """Flat ``theta`` for physical ``values`` (name -> value; the start values where missing)."""
        values = {canonical(k): v for k, v in (values or {}).items()}
        unknown = sorted(set(values) - set(self.names))
        if unknown:
            raise ValueError(
                f"Parameters.theta: {', '.join(unknown)} not free (free: {', '.join(self.names)})"
            )
        parts = [f.to_theta(values.get(f.name, f.start)) for f in self.items]
        return np.concatenate(parts) if parts else np.zeros(0)


def parameters(scene: sc.Scene, free) -> Parameters:
    """Parameters from ``free``: names (``"erosion.k,erosion.tau_c"`` or a list), or a dict
    ``name -> start value`` or ``name -> {start, transform, bounds}``."""
    if isinstance(free, str):
        free = [s for s in free.split(",") if s.strip()]
    if not free:
        raise ValueError("no free parameters given (name at least one, e.g. erosion.k)")
    items = []
    specs = free.items() if isinstance(free, dict) else ((n, None) for n in free)
    for name, spec in specs:
        if isinstance(spec, dict):
            items.append(resolve(scene, name, spec.get("start"), spec.get("transform"), spec.get("bounds")))
        else:
            items.append(resolve(scene, name, spec))
    names = [f.name for f in items]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"free parameters named twice: {', '.join(dupes)}")
    return Parameters(tuple(items))


def describe(value) -> str:
    """A short text of a physical value for messages (maps by their range)."""
    v = np.asarray(value, float)
    if v.shape == ():
        return f"{float(v):.6g}"
    return f"map {v.shape} in [{np.nanmin(v):.4g}, {np.nanmax(v):.4g}]"
