"""Free parameters named by their scene path, with transforms that keep them valid.

A free parameter is a constant (or a whole map) of ``jaxerode.world.Params`` picked by the key
path a user writes in a scene file: ``bodies.rock.erosion.k``, ``acid.B``, ``sediment.radius``,
``bodies.rock.erosion.tau_c_map``. The optimiser works on an unconstrained vector ``theta``; each
parameter maps its slice of ``theta`` to physical units through its transform:

* ``log``: ``x = x0 exp(theta)`` for positive constants (the default for rates, stresses, radii),
  so ``theta = 0`` at the start and a step of 0.1 is a 10% change whatever the units;
* ``bounded``: ``x = lo + (hi - lo) sigmoid(theta)`` for a constant between two bounds;
* ``linear``: ``x = x0 + scale theta`` (``scale = |x0|`` or 1), for constants of either sign.

A shorthand without ``bodies.<name>.`` (``erosion.k``, ``acid.A``) sets the constant of every body
that has the law, as one shared value. ``settling.*`` is another name for ``sediment.*``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxerode import scene as sc
from jaxerode.world import Params

TRANSFORMS = ("log", "bounded", "linear")

# (law, constant) -> (default transform, default bounds or None, unit text); per-body constants.
_BODY_LAWS = {
    "erosion": {
        "k": ("log", None, "(length/time)/stress^a"),
        "K": ("log", None, "stress time^m"),
        "m": ("log", None, "1"),
        "a": ("log", None, "1"),
        "tau_c": ("log", None, "stress"),
        "tau_c_map": ("log", None, "stress, per body cell"),
    },
    "acid": {
        "A": ("log", None, "length/time"),
        "B": ("log", None, "temperature"),
        "molar_mass": ("log", None, "mass/mole"),
        "etch": ("bounded", (0.0, 0.5), "1"),
    },
}
_ACID_GLOBAL = {
    "heat": ("linear", None, "energy/mole"),
    "heat_capacity": ("log", None, "energy/(volume temperature)"),
    "temperature": ("log", None, "temperature"),
}
_SEDIMENT = {
    "radius": ("log", None, "length"),
    "particle_density": ("log", None, "mass/length^3"),
    "fluid_density": ("log", None, "mass/length^3"),
    "viscosity": ("log", None, "mass/(length time)"),
    "c_max": ("bounded", (0.0, 1.0), "1"),
    "n": ("log", None, "1"),
}


@dataclasses.dataclass(frozen=True)
class FreeParameter:
    """One free parameter: where it lives in ``Params``, its start value and its transform.

    Attributes:
        name: the scene path (``bodies.rock.erosion.k``).
        size: how many entries of ``theta`` it takes (1, or the cells of a map).
        shape: the shape of its physical value (``()`` or the body grid's shape).
        start: its start value in physical units (numpy).
        transform: ``"log"``, ``"bounded"`` or ``"linear"``.
        bounds: ``(lo, hi)`` for ``"bounded"``.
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

    def to_physical(self, theta):
        """Physical value (units of ``unit``) from this parameter's slice of ``theta``."""
        theta = jnp.reshape(theta, self.shape)
        x0 = jnp.asarray(self.start, theta.dtype)
        if self.transform == "log":
            return x0 * jnp.exp(theta)
        if self.transform == "bounded":
            lo, hi = self.bounds
            return lo + (hi - lo) * jax.nn.sigmoid(theta + jnp.asarray(self._logit0(), theta.dtype))
        scale = jnp.where(jnp.abs(x0) > 0, jnp.abs(x0), 1.0)
        return x0 + scale * theta

    def _logit0(self):
        lo, hi = self.bounds
        p = np.clip((np.asarray(self.start, float) - lo) / (hi - lo), 1e-6, 1 - 1e-6)
        return np.log(p / (1 - p))

    def to_theta(self, value) -> np.ndarray:
        """The slice of ``theta`` (flat numpy) that gives the physical ``value``."""
        x = np.broadcast_to(np.asarray(value, float), self.shape)
        x0 = np.asarray(self.start, float)
        if self.transform == "log":
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.log(x / x0)
        elif self.transform == "bounded":
            lo, hi = self.bounds
            p = np.clip((x - lo) / (hi - lo), 1e-12, 1 - 1e-12)
            t = np.log(p / (1 - p)) - self._logit0()
        else:
            scale = np.where(np.abs(x0) > 0, np.abs(x0), 1.0)
            t = (x - x0) / scale
        if not np.all(np.isfinite(t)):
            raise ValueError(
                f"free parameter {self.name}: {value!r} is outside its {self.transform} transform"
            )
        return t.reshape(-1)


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
    """(name, slot) of the bodies that have ``law`` (``erosion`` or ``acid``)."""
    flag = {"erosion": "erodes", "acid": "reacts"}[law]
    return [(b.name, b.slot) for b in scene.bodies if getattr(b, flag)]


def available(scene: sc.Scene) -> list[str]:
    """Every free-parameter name the scene has, in a stable order."""
    p = scene.params
    names = []
    for law in ("erosion", "acid"):
        if getattr(p, law) is None:
            continue
        bodies = _slots(scene, law)
        if not bodies:
            continue
        consts = list(_BODY_LAWS[law])
        names += [f"{law}.{c}" for c in consts if not (c == "tau_c_map" and len(bodies) > 1)]
        for name, _ in bodies:
            names += [f"bodies.{name}.{law}.{c}" for c in consts]
        if law == "acid":
            names += [f"acid.{c}" for c in _ACID_GLOBAL]
    if p.sediment is not None:
        names += [f"sediment.{c}" for c in _SEDIMENT]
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
    if parts[0] in ("erosion", "acid") and parts[1] in _BODY_LAWS[parts[0]]:
        law, const = parts
        slots = [s for _, s in _slots(scene, law)]
    elif parts[0] == "bodies" and len(parts) == 4:
        _, body, law, const = parts
        slots = [s for n, s in _slots(scene, law) if n == body]
    else:
        law = const = None
    if law is not None:
        default_transform, default_bounds, unit = _BODY_LAWS[law][const]
        field = "tau_c" if const == "tau_c_map" else const
        get_all = lambda q, law=law, field=field: getattr(getattr(q, law), field)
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
        default_transform, default_bounds, unit = _ACID_GLOBAL[parts[1]]
        getter = lambda q, c=parts[1]: getattr(q.acid, c)
        get, put = getter, lambda q, v, g=getter: eqx.tree_at(g, q, jnp.asarray(v, g(q).dtype))
        current = float(getter(p))
    elif parts[0] == "sediment":
        default_transform, default_bounds, unit = _SEDIMENT[parts[1]]
        getter = lambda q, c=parts[1]: getattr(q.sediment, c)
        get, put = getter, lambda q, v, g=getter: eqx.tree_at(g, q, jnp.asarray(v, g(q).dtype))
        current = float(getter(p))
    elif parts[0] == "bodies" and parts[-1] == "speed":
        slot = next(b.slot for b in scene.bodies if b.name == parts[1])
        default_transform, default_bounds, unit = "linear", None, "length/time"
        get, put = _set_per_body(lambda q: q.body_speed, [slot], ())
        current = float(np.asarray(p.body_speed)[slot])
    elif parts[0] == "fields":
        field = parts[1]
        default_transform, default_bounds, unit = "log", None, "length^2/time"

        def get(q, f=field):
            return q.kappa[f]

        def put(q, v, f=field):
            return eqx.tree_at(lambda r: r.kappa[f], q, jnp.asarray(v, q.kappa[f].dtype))

        current = float(p.kappa[field])
    else:  # fluid.*
        attr = parts[1]
        default_transform, default_bounds, unit = (
            "log",
            None,
            {
                "viscosity": "length^2/time",
                "buoyancy_density": "1/[field]",
                "buoyancy_temperature": "1/[temperature]",
            }[attr],
        )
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
    bounds = tuple(float(b) for b in (bounds or default_bounds or ())) or None
    if transform == "bounded" and bounds is None:
        raise ValueError(f"free parameter {name}: the bounded transform needs bounds (lo, hi)")
    x0 = np.broadcast_to(np.asarray(current if start is None else start, float), shape).copy()
    _check_start(canonical, x0, transform, bounds)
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
        values = values or {}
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
