"""Topological cleanup of the lumen: each segment becomes a solid ball (boundary genus 0).

Fenestrated folds, touching folds and noise leave handles (tunnels) and
cavities in the lumen; the flattening stage needs a surface of genus 0.
The cleanup keeps as much of the segmentation as it can:

1. cavities (tissue specks enclosed by lumen) are filled into the lumen;
2. the lumen is regrown from its deepest voxel by adding only *simple*
   voxels (ones whose addition changes no topology: one 26-connected
   object component and one 6-connected background component in their
   neighbourhood), deepest first, in the eight parity subfields so that
   voxels added together never touch. The growth reaches everything but a
   thin cut across each handle, placed where the lumen is thinnest (the
   hole in a fold), since thin places come last;
3. the result is checked with the Euler characteristic (1 for a ball).

This is topology-preserving region growing in the sense of the
dissertation's [53, 55] (Han, Xu and Prince; Wood et al.): the minimal change
for handles through thin structures. The simple-point test is computed per
26-neighbourhood configuration and cached.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import ndimage
from skimage.measure import euler_number

__all__ = ["TopologyReport", "euler_characteristic", "is_simple_configuration", "clean_topology"]

# The 26 neighbours of a voxel in a fixed order; bit i of a configuration is neighbour i.
_OFFSETS = np.array([(dz, dy, dx) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dz, dy, dx) != (0, 0, 0)])
_ADJ26 = [
    [j for j in range(26) if j != i and np.abs(_OFFSETS[i] - _OFFSETS[j]).max() == 1] for i in range(26)
]
_N18 = [i for i in range(26) if np.abs(_OFFSETS[i]).sum() <= 2]
_N6 = [i for i in range(26) if np.abs(_OFFSETS[i]).sum() == 1]
_ADJ6_IN18 = {
    i: [j for j in _N18 if j != i and np.abs(_OFFSETS[i] - _OFFSETS[j]).sum() == 1] for i in _N18
}


@lru_cache(maxsize=1 << 20)
def is_simple_configuration(code: int) -> bool:
    """Whether the centre voxel is simple given its 26 neighbours (bit i set: neighbour i is object).

    Simple (for 26-connected object, 6-connected background): the object in
    the neighbourhood forms exactly one 26-component, and the background in
    the 18-neighbourhood has exactly one 6-component touching the centre's
    6-neighbours.
    """
    obj = [i for i in range(26) if code >> i & 1]
    if not obj:
        return False
    # One 26-connected object component.
    if len(_flood(obj[0], _ADJ26, lambda j: code >> j & 1)) != len(obj):
        return False
    # One 6-connected background component (in N18) among those touching the 6-neighbours.
    bg6 = [i for i in _N6 if not code >> i & 1]
    if not bg6:
        return False
    seen = _flood(bg6[0], _ADJ6_IN18, lambda j: not code >> j & 1)
    return all(i in seen for i in bg6)


def _flood(start: int, adjacency, member) -> set[int]:
    """Neighbour positions reachable from ``start`` through positions where ``member`` holds."""
    seen = {start}
    stack = [start]
    while stack:
        for j in adjacency[stack.pop()]:
            if j not in seen and member(j):
                seen.add(j)
                stack.append(j)
    return seen


def _structure(connectivity: int) -> np.ndarray:
    return ndimage.generate_binary_structure(3, 1 if connectivity == 6 else 3)


def _cavities(mask: np.ndarray, connectivity: int) -> np.ndarray:
    """Background voxels not connected to the outside (with the background's connectivity)."""
    background_conn = 26 if connectivity == 6 else 6
    labels, _ = ndimage.label(np.pad(~mask, 1, constant_values=True), structure=_structure(background_conn))
    outside = labels[0, 0, 0]
    return (labels != outside)[1:-1, 1:-1, 1:-1] & ~mask


def euler_characteristic(mask: np.ndarray, connectivity: int = 6) -> int:
    """Euler characteristic of a binary solid: components - tunnels + cavities.

    ``connectivity`` is the object's (6 or 26); the background takes the other.
    For 6-connectivity the voxel centres span a cubical complex whose cells
    are counted directly: voxels - face-adjacent pairs + 2x2 squares - 2x2x2
    blocks (a few boolean passes, much faster than a lookup-table filter).
    """
    if connectivity != 6:
        return int(euler_number(np.pad(mask, 1), connectivity=3))
    m = np.asarray(mask, dtype=bool)
    chi = int(np.count_nonzero(m))
    pairs = [m[1:] & m[:-1], m[:, 1:] & m[:, :-1], m[:, :, 1:] & m[:, :, :-1]]
    chi -= sum(int(np.count_nonzero(p)) for p in pairs)
    zy = pairs[0][:, 1:] & pairs[0][:, :-1]  # squares in the z-y planes
    zx = pairs[0][:, :, 1:] & pairs[0][:, :, :-1]
    yx = pairs[1][:, :, 1:] & pairs[1][:, :, :-1]
    chi += int(np.count_nonzero(zy)) + int(np.count_nonzero(zx)) + int(np.count_nonzero(yx))
    chi -= int(np.count_nonzero(zy[:, :, 1:] & zy[:, :, :-1]))  # 2x2x2 blocks
    return chi


@dataclass(frozen=True)
class TopologyReport:
    """What the cleanup did to one segment.

    ``handle_cut_voxels`` left the lumen (cuts across lumen handles, such as
    the hole of a fenestrated fold); ``bridge_removed_voxels`` joined it
    (cuts through tissue bridges across the lumen, such as touching folds).
    """

    label: int
    euler_before: int
    euler_after: int
    cavities_filled_voxels: int
    handle_cut_voxels: int
    bridge_removed_voxels: int = 0


def _neighbour_codes(obj_flat: np.ndarray, idx: np.ndarray, strides: np.ndarray) -> np.ndarray:
    code = np.zeros(idx.shape, dtype=np.int64)
    for bit, off in enumerate(_OFFSETS):
        code |= obj_flat[idx + int(off @ strides)].astype(np.int64) << bit
    return code


_ALL26 = (1 << 26) - 1


def _simple(codes: np.ndarray, object_connectivity: int) -> np.ndarray:
    uniq, inverse = np.unique(codes, return_inverse=True)
    if object_connectivity == 26:
        ok = np.fromiter((is_simple_configuration(int(c)) for c in uniq), dtype=bool, count=uniq.size)
    else:  # (6, 26): by duality, simple for the object iff (26, 6)-simple for its complement
        ok = np.fromiter((is_simple_configuration(_ALL26 ^ int(c)) for c in uniq), dtype=bool, count=uniq.size)
    return ok[inverse]


def _ball_core(target: np.ndarray, depth: np.ndarray, connectivity: int) -> np.ndarray | None:
    """A deep part of ``target`` that is already a topological ball, to start the growth from.

    Growing voxel by voxel is the slow part; the deep interior of a colon
    segment is usually a plain solid tube. The deepest threshold whose
    6-connected core around the deepest voxel has Euler characteristic 1
    and no cavities is taken (None when none qualifies).
    """
    inside = depth[target]
    if inside.size < 1000:
        return None
    seed = np.unravel_index(int(np.argmax(np.where(target, depth, 0))), target.shape)  # depth: uint16, 0 outside
    for q in (0.35, 0.5, 0.65, 0.8):
        level = float(np.quantile(inside, q))
        core = target & (depth >= level)
        labels, _ = ndimage.label(core, structure=_structure(connectivity))
        if labels[seed] == 0:
            continue
        core = labels == labels[seed]
        box = ndimage.find_objects(core.astype(np.uint8))[0]
        if euler_characteristic(core[box], connectivity) == 1 and not _cavities(core[box], connectivity).any():
            return core
    return None


def _grow_ball(
    target: np.ndarray, depth: np.ndarray, connectivity: int, levels: int = 24, start: np.ndarray | None = None
) -> np.ndarray:
    """The largest set of ``target`` voxels reachable by simple additions, deepest first.

    The growth starts from ``start`` when given (its topology is kept), else
    from a deep core that is a ball. Outside ``start`` the array must have a
    layer of non-target voxels on every side.
    """
    shape = target.shape
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    tgt = target.ravel()
    dep = depth.ravel()
    core = start if start is not None else _ball_core(target, depth, connectivity)
    if core is None:
        obj = np.zeros(target.size, dtype=bool)
        obj[int(np.argmax(np.where(tgt, dep, 0)))] = True
    else:
        obj = core.ravel().copy()
    six = np.array([int(o @ strides) for o in _OFFSETS[_N6]])
    queued = np.zeros(target.size, dtype=bool)

    def enqueue(added: np.ndarray) -> np.ndarray:
        new = (added[:, None] + six[None, :]).ravel()
        new = new[tgt[new] & ~obj[new] & ~queued[new]]
        new = np.unique(new)
        queued[new] = True
        return new

    # The initial frontier: the 6-neighbours of the starting object (its shell).
    shell = ndimage.binary_dilation(obj.reshape(shape)) & target & ~obj.reshape(shape)
    frontier = np.flatnonzero(shell)
    queued[frontier] = True
    remaining = dep[tgt & ~obj]
    thresholds = np.quantile(remaining, np.linspace(1, 0, levels + 1)[1:]) if remaining.size else []
    for level in thresholds:
        while True:
            frontier = frontier[~obj[frontier]]
            ready = frontier[dep[frontier] >= level]
            if ready.size == 0:
                break
            coords = np.unravel_index(ready, shape)
            subfield = (coords[0] % 2) * 4 + (coords[1] % 2) * 2 + coords[2] % 2
            added_any = False
            for field in range(8):
                cand = ready[subfield == field]
                if cand.size == 0:
                    continue
                ok = cand[_simple(_neighbour_codes(obj, cand, strides), connectivity)]
                if ok.size:
                    obj[ok] = True
                    added_any = True
                    frontier = np.concatenate([frontier, enqueue(ok)])
            if not added_any:
                break
    return obj.reshape(shape)


def _depth(mask: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Distance to the background in quarter millimetres (uint16).

    It only orders the growth, so large crops take it at half resolution and
    carry it back by repetition; inside the mask it is at least 1.
    """
    if mask.size < 4_000_000:
        dist = ndimage.distance_transform_edt(mask, sampling=spacing)
    else:
        dist = ndimage.distance_transform_edt(mask[::2, ::2, ::2], sampling=spacing * 2)
    q = np.minimum(np.rint(dist * 4), 65535).astype(np.uint16)
    if mask.size >= 4_000_000:
        for axis in range(3):
            q = np.repeat(q, 2, axis=axis)
        q = q[: mask.shape[0], : mask.shape[1], : mask.shape[2]]
    return np.where(mask, np.maximum(q, 1), 0).astype(np.uint16)


def clean_topology(
    labels: np.ndarray, *, spacing_mm=(1.0, 1.0, 1.0), connectivity: int = 6
) -> tuple[np.ndarray, tuple[TopologyReport, ...]]:
    """Make every lumen segment of ``labels`` a topological ball.

    Parameters
    ----------
    labels : (Z, Y, X) int
        Segment labels (0 background), e.g. :attr:`~.lumen.LumenResult.labels`.

    Returns
    -------
    cleaned : (Z, Y, X) int32
        The same labels with cavities filled and handles cut.
    reports : tuple of TopologyReport
    """
    out = np.zeros(labels.shape, dtype=np.int32)
    reports = []
    for label, sl in enumerate(ndimage.find_objects(labels.astype(np.int32)), start=1):
        if sl is None:
            continue
        # Crop with a margin of one voxel of background.
        box = tuple(slice(max(s.start - 1, 0), min(s.stop + 1, n)) for s, n in zip(sl, labels.shape))
        seg = np.pad(labels[box] == label, 1)
        before = euler_characteristic(seg, connectivity)
        filled = seg | _cavities(seg, connectivity)
        # Keep other segments' voxels out of the filling.
        others = np.pad((labels[box] != label) & (labels[box] != 0), 1)
        filled &= ~others
        cavities = int(np.count_nonzero(filled & ~seg))
        depth = _depth(filled, np.asarray(spacing_mm, dtype=float))
        ball = _grow_ball(filled, depth, connectivity)
        cut = int(np.count_nonzero(filled & ~ball))
        bridges = 0
        if cut > BRIDGE_CHECK_VOXELS:
            # A large cut may be the lumen side of a tissue bridge (touching folds): removing
            # the bridge instead is the smaller change. Try the tissue side and keep the smaller.
            alternative = _cut_tissue_bridges(filled, others, connectivity)
            if alternative is not None and np.count_nonzero(alternative & ~filled) < cut:
                bridges = int(np.count_nonzero(alternative & ~filled))
                ball, cut = alternative, 0
        after = euler_characteristic(ball, connectivity)
        core = ball[1:-1, 1:-1, 1:-1]
        region = out[box]
        region[core] = label
        reports.append(TopologyReport(label, before, after, cavities, cut, bridges))
    return out, tuple(reports)


#: Cuts across the lumen smaller than this are taken as they are (they are as thin as
#: cuts get); larger ones are compared with removing tissue bridges instead.
BRIDGE_CHECK_VOXELS = 20
#: How far from the lumen (voxels) tissue may be opened to cut a bridge.
BRIDGE_BAND_VOXELS = 3


def _cut_tissue_bridges(lumen: np.ndarray, others: np.ndarray, connectivity: int) -> np.ndarray | None:
    """The lumen plus the thinnest cuts through tissue bridges, or None if that does not give a ball.

    The tissue (the dual object, with the other connectivity) is regrown by
    simple points from everything farther than a few voxels from the lumen,
    farthest first; the band voxels it cannot reach without closing a loop
    are the cuts through the bridges, and join the lumen.
    """
    # Room for the band and one more layer around it, so the growth never meets the edge.
    pad = BRIDGE_BAND_VOXELS + 1
    lumen = np.pad(lumen, pad)
    others = np.pad(others, pad)
    tissue = ~lumen
    rings = [lumen]
    for _ in range(BRIDGE_BAND_VOXELS):
        rings.append(ndimage.binary_dilation(rings[-1]))
    band = rings[-1] & tissue & ~others
    if not band.any():
        return None
    # Depth in the band: 1 next to the lumen, growing outwards (farthest first).
    depth = np.zeros(lumen.shape, dtype=np.uint16)
    for k in range(BRIDGE_BAND_VOXELS, 0, -1):
        depth[rings[k] & ~rings[k - 1] & band] = BRIDGE_BAND_VOXELS + 1 - k
    depth[tissue & ~band] = BRIDGE_BAND_VOXELS + 2
    tissue_conn = 26 if connectivity == 6 else 6
    grown = _grow_ball(tissue, depth, tissue_conn, levels=BRIDGE_BAND_VOXELS + 1, start=tissue & ~band)
    result = lumen | (band & ~grown)
    if euler_characteristic(result, connectivity) != 1 or _cavities(result, connectivity).any():
        return None
    inner = np.zeros(result.shape, dtype=bool)
    inner[pad:-pad, pad:-pad, pad:-pad] = True
    if (result & ~lumen & ~inner).any():
        return None  # a cut would fall outside the crop: keep the lumen-side cut instead
    return result[pad:-pad, pad:-pad, pad:-pad]
