"""Splitting bodies into pieces (paper 4.3), on the host between frames; never differentiated.

A body whose inside cells (``phi < 0``) fall into several connected components (face neighbours,
scikit-image's labels) becomes one body per piece. The largest piece keeps the parent's slot and
name; each other piece takes a free slot (the stack grows, doubling, when none is free: one
recompilation) and the name ``<parent>.<k>``. A piece keeps the parent's grid, frame, density and
velocities: with the same frame its rigid velocity field is the parent's, so its centre of mass
moves at ``v0 + omega x d`` (equation 6) and it turns with the parent's angular velocity. Its
level set is the parent's near the piece and the distance to the piece elsewhere. It inherits the
parent's constants (erosion, acid, a registered law's) and kind. Pieces with fewer than
``split.min_cells`` inside cells are removed; their mass goes to the field ``split.into`` (at the
fluid cell of their centre of mass) or is reported as removed.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import bodies as solid
from ._phenomena import acid as acid_law
from ._phenomena import erosion as erosion_law


@dataclasses.dataclass(frozen=True)
class Split:
    """One split, as the summary and the checkpoint record it.

    Attributes:
        frame: the frame after which it happened.
        parent: the body's name; slot: its slot.
        pieces: ``(name, slot, mass)`` per piece, the parent's own slot first (mass units).
        removed: mass of the pieces too small to keep (mass units).
    """

    frame: int
    parent: str
    slot: int
    pieces: tuple[tuple[str, int, float], ...]
    removed: float = 0.0

    def record(self) -> dict:
        return {
            "frame": self.frame,
            "parent": self.parent,
            "slot": self.slot,
            "pieces": [{"name": n, "slot": s, "mass": m} for n, s, m in self.pieces],
            "removed_mass": self.removed,
        }

    @staticmethod
    def from_record(r: dict) -> Split:
        pieces = tuple((p["name"], int(p["slot"]), float(p["mass"])) for p in r["pieces"])
        return Split(int(r["frame"]), r["parent"], int(r["slot"]), pieces, float(r["removed_mass"]))


# ---------------------------------------------------------------------------------------------
# The scene's layout: capacity, constants and names of the pieces (no level sets).


def _off(constants, key) -> float:
    return float(constants[key].off)


def _per_body_params(params, config):
    """``(getter, off value)`` of every per-slot leaf of ``params`` (first axis the slot)."""
    out = [(lambda p: p.body_speed, 0.0)]
    if params.erosion is not None:
        for key in ("k", "K", "m", "a", "tau_c"):
            out.append((lambda p, key=key: getattr(p.erosion, key), _off(erosion_law.CONSTANTS, key)))
    if params.acid is not None:
        for key in ("A", "B", "molar_mass", "etch"):
            out.append((lambda p, key=key: getattr(p.acid, key), _off(acid_law.BODY_CONSTANTS, key)))
    for law in config.laws:
        for key, spec in law.constants.items():
            out.append((lambda p, n=law.name, key=key: p.laws[n][key], float(spec.off)))
    return out


def _grow(scene, capacity: int):
    """``scene`` with room for ``capacity`` body slots: the stack, the Config and the per-slot
    constants grown (new slots empty, their constants the laws' off values)."""
    config, params, state = scene.config, scene.params, scene.state
    old = config.bodies.capacity
    if capacity <= old:
        return scene
    bodies = state.bodies
    bigger = solid.empty(capacity, bodies.shape, bodies.phi.dtype)
    bodies = jax.tree.map(lambda big, o: big.at[:old].set(o), bigger, bodies)
    settings = dataclasses.replace(config.bodies, capacity=capacity)
    config = dataclasses.replace(config, bodies=settings)
    getters = _per_body_params(params, scene.config)
    grown = []
    for get, off in getters:
        a = get(params)
        pad = jnp.full((capacity - old,) + a.shape[1:], off, a.dtype)
        grown.append(jnp.concatenate([a, pad]))
    params = eqx.tree_at(lambda p: [g(p) for g, _ in getters], params, grown)
    state = eqx.tree_at(lambda s: s.bodies, state, bodies)
    return dataclasses.replace(scene, config=config, params=params, state=state)


def _copy_slot(scene, src: int, dst: int):
    """The per-slot constants of slot ``src`` copied to ``dst``, and ``src``'s sediment-ground
    membership."""
    params, config = scene.params, scene.config
    getters = _per_body_params(params, config)
    params = eqx.tree_at(
        lambda p: [g(p) for g, _ in getters],
        params,
        [g(params).at[dst].set(g(params)[src]) for g, _ in getters],
    )
    sed = config.sediment
    if sed is not None and src in sed.ground and dst not in sed.ground:
        sed = dataclasses.replace(sed, ground=tuple(sorted(sed.ground + (dst,))))
        config = dataclasses.replace(config, sediment=sed)
    return dataclasses.replace(scene, params=params, config=config)


def layout(scene, split: Split):
    """``scene`` after ``split``: capacity, constants and :class:`~jaxerode.scene.BodyInfo` of its
    pieces (the state's level sets are :func:`split_bodies`' business; on ``--resume`` they come
    from the checkpoint)."""
    need = 1 + max((s for _, s, _ in split.pieces), default=split.slot)
    cap = scene.config.bodies.capacity
    while cap < need:
        cap *= 2
    scene = _grow(scene, cap)
    parent = next(b for b in scene.bodies if b.slot == split.slot)
    infos = list(scene.bodies)
    for name, slot, _ in split.pieces[1:]:
        scene = _copy_slot(scene, split.slot, slot)
        infos.append(dataclasses.replace(parent, name=name, slot=slot, parent=parent.name))
    return dataclasses.replace(scene, bodies=tuple(infos))


# ---------------------------------------------------------------------------------------------
# Finding the pieces.


def pieces_of(phi: np.ndarray, min_cells: int):
    """Connected components of ``phi < 0`` (face neighbours): the label array and, largest first,
    the labels of the pieces with at least ``min_cells`` cells and of the smaller ones."""
    from skimage import measure  # on first use: importing jaxerode does not pull it in

    inside = phi < 0
    labels = measure.label(inside, connectivity=1, background=0)
    counts = np.bincount(labels.ravel())[1:]
    order = np.argsort(-counts, kind="stable") + 1
    keep = [int(i) for i in order if counts[i - 1] >= min_cells]
    small = [int(i) for i in order if counts[i - 1] < min_cells]
    return labels, keep, small


# Cells of margin around a piece's box where its level set is computed exactly; farther out
# the distance to the box stands in (a lower bound of the distance to the piece, and positive).
MARGIN = 8


def piece_level_set(phi: np.ndarray, labels: np.ndarray, label: int, spacing, box=None) -> np.ndarray:
    """The level set of piece ``label`` (local length): within ``MARGIN`` cells of the piece's box
    (``box``, slices; default from the labels) the parent's ``phi`` where the piece is the
    nearest piece, else the distance to the piece (cell centres, less half a cell); farther out
    the distance to the box."""
    from scipy import ndimage

    h = np.asarray(spacing, np.float64)
    half = 0.5 * float(np.min(h))
    if box is None:
        box = ndimage.find_objects(labels == label)[0]
    crop = tuple(slice(max(sl.start - MARGIN, 0), min(sl.stop + MARGIN, n)) for sl, n in zip(box, phi.shape))
    lab = labels[crop]
    mine = lab == label
    others = (lab > 0) & ~mine
    d_mine = ndimage.distance_transform_edt(~mine, sampling=h)
    d_other = (
        ndimage.distance_transform_edt(~others, sampling=h) if others.any() else np.full(lab.shape, np.inf)
    )
    near = mine | ((d_mine <= d_other) & ~others)
    inner = np.where(near, phi[crop], np.maximum(d_mine - half, half))
    # outside the crop: the distance from each cell centre to the piece's box of cell centres
    idx = np.meshgrid(*[np.arange(n) for n in phi.shape], indexing="ij", sparse=True)
    gap2 = 0.0
    for a, (sl, ix) in enumerate(zip(box, idx)):
        over = np.maximum(np.maximum(sl.start - ix, ix - (sl.stop - 1)), 0) * h[a]
        gap2 = gap2 + over**2
    out = np.broadcast_to(np.maximum(np.sqrt(gap2), half), phi.shape).astype(phi.dtype)
    out[crop] = inner
    return out


@functools.lru_cache(maxsize=8)
def _mass_fn(_shape):
    return jax.jit(lambda b: solid.mass_properties(b).mass)


def _piece_masses(bodies_host, slot, phis) -> list[float]:
    """Smoothed masses (equation 4) of level sets ``phis`` on slot ``slot``'s grid and density."""
    if not phis:
        return []
    one = jax.tree.map(lambda a: np.asarray(a)[slot : slot + 1], bodies_host)
    stack = jax.tree.map(lambda a: np.repeat(a, len(phis), axis=0), one)
    stack = eqx.tree_at(
        lambda b: b.phi, stack, np.stack([np.asarray(p, np.asarray(one.phi).dtype) for p in phis])
    )
    return [float(m) for m in np.asarray(_mass_fn((len(phis),) + tuple(one.phi.shape[1:]))(stack))]


def split_bodies(scene, state, frame: int):
    """Split every active body of ``state`` whose inside falls apart (see the module docstring).

    Returns ``(scene, state, splits)``: the scene laid out for the pieces (:func:`layout`), the
    state with their level sets and the removed pieces' mass in ``split.into``, and one
    :class:`Split` per body that split or lost a small piece."""
    cfg = scene.split
    host = jax.device_get(state.bodies)
    events = []
    for info in list(scene.bodies):
        i = info.slot
        if not bool(np.asarray(host.active)[i]):
            continue
        phi = np.asarray(host.phi[i], np.float64)
        labels, keep, small = pieces_of(phi, cfg.min_cells)
        if len(keep) <= 1 and not small:
            continue
        spacing = np.asarray(host.spacing[i], np.float64)
        from scipy import ndimage

        boxes = ndimage.find_objects(labels)
        phis = [piece_level_set(phi, labels, lab, spacing, boxes[lab - 1]) for lab in keep]
        masses = _piece_masses(host, i, phis + ([phi] if small else []))
        removed = 0.0
        if small:
            whole = masses.pop()
            removed = max(whole - sum(masses), 0.0)
        bodies = state.bodies
        free = [s for s in range(scene.config.bodies.capacity) if not bool(np.asarray(bodies.active)[s])]
        taken = {b.slot for b in scene.bodies}
        free = [s for s in free if s not in taken]
        slots = [i]
        next_slot = scene.config.bodies.capacity
        for _ in phis[1:]:
            if free:
                slots.append(free.pop(0))
            else:
                slots.append(next_slot)
                next_slot += 1
        names = [info.name] + [f"{info.name}.{k}" for k in range(1, len(phis))]
        event = Split(frame, info.name, i, tuple(zip(names, slots, masses)), removed)
        scene = layout(dataclasses.replace(scene, state=state), event)
        state = _place_pieces(scene.state, i, slots, phis)
        if removed > 0 and cfg.into is not None:
            state = _deposit(state, scene, host, i, phi, labels, small, removed)
        if not phis:  # everything was too small: the body is gone
            state = eqx.tree_at(lambda s: s.bodies, state, solid.remove_body(state.bodies, i))
        events.append(event)
    return dataclasses.replace(scene, state=state), state, events


def _place_pieces(state, parent: int, slots, phis):
    bodies = state.bodies
    dtype = bodies.phi.dtype

    for slot, p in zip(slots, phis):
        if slot != parent:
            # every per-slot field copied from the parent (frame, velocities, density, kind, ...)
            bodies = jax.tree.map(lambda f, slot=slot: f.at[slot].set(f[parent]), bodies)
        bodies = eqx.tree_at(lambda b: b.phi, bodies, bodies.phi.at[slot].set(jnp.asarray(p, dtype)))
    return eqx.tree_at(lambda s: s.bodies, state, bodies)


def _deposit(state, scene, host, slot, phi, labels, small, mass):
    """Put ``mass`` into the field ``split.into`` at the fluid cell of the small pieces' centre."""
    cells = np.isin(labels, small)
    local = np.asarray(
        solid.Bodies.local_points(jax.tree.map(lambda a: np.asarray(a)[slot : slot + 1], host))
    )[0]
    frame = jax.tree.map(lambda a: np.asarray(a)[slot], host.frame)
    centre_local = local[cells].mean(axis=0)
    centre = np.asarray(frame.scale * frame.rotation @ centre_local + frame.translation)
    g = scene.config.grid
    idx = tuple(
        int(np.clip(math.floor((centre[a] - g.origin[a]) / g.spacing[a]), 0, g.shape[a] - 1))
        for a in range(g.ndim)
    )
    name = scene.split.into
    field = state.scalars[name]
    field = field.at[idx].add(mass / g.cell_volume)
    return eqx.tree_at(lambda s: s.scalars, state, {**state.scalars, name: field})
