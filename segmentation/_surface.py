"""The colon wall as a triangle mesh: sub-voxel extraction, repair, and opening into a cylinder.

For each (topologically cleaned) lumen segment:

1. marching cubes on the partial-volume tissue fraction at its 0.5 level,
   with the cleaned labels imposed (cut handle voxels count as tissue,
   filled cavities as lumen), in physical spacing;
2. repair and improvement with pymeshlab: duplicate and degenerate
   elements (and non-manifold elements and small pieces, should marching
   cubes ever leave any), isotropic remeshing to about the voxel size, and a few steps of Taubin smoothing
   (which does not shrink polyps the way Laplacian smoothing does); the
   closed surface is checked to be a genus-0 manifold (manifold3d);
3. the two ends of the segment, found as the two geodesically farthest
   points of its lumen, are cut off across the centre line at a few
   millimetres from each tip, leaving a topological cylinder: one
   component, genus 0, exactly two boundary loops.

Vertices are in patient coordinates (LPS mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage.measure import marching_cubes

from ..rendering import Volume

from ._ends import find_segment_ends
from .errors import SegmentationError, SurfaceError

__all__ = ["ColonSurface", "boundary_loops", "extract_wall_surface", "mesh_topology", "open_segment_ends"]


@dataclass(frozen=True, eq=False)
class ColonSurface:
    """The inner colon wall of one lumen segment as an open cylinder.

    Attributes
    ----------
    label : int
        The lumen segment.
    vertices_lps_mm : (n, 3) float64
    faces : (m, 3) int32
        Counter-clockwise seen from the lumen: normals point into the lumen.
    boundary_loops : tuple of (k,) int arrays
        The two cut loops, the one nearer the rectal end (more inferior) first.
    end_points_lps_mm : (2, 3) float64
        The segment's tips, in the same order.
    closed_faces : int
        Faces of the closed surface before the ends were opened.
    """

    label: int
    vertices_lps_mm: np.ndarray
    faces: np.ndarray
    boundary_loops: tuple[np.ndarray, ...]
    end_points_lps_mm: np.ndarray
    closed_faces: int


def _edge_keys(edges: np.ndarray) -> np.ndarray:
    """One int64 per undirected edge (1-D keys sort far faster than rows)."""
    lo, hi = np.minimum(edges[:, 0], edges[:, 1]), np.maximum(edges[:, 0], edges[:, 1])
    return lo * (int(hi.max(initial=0)) + 1) + hi


def _edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Directed edges of the faces, how many faces use each one's undirected edge, and the edge count."""
    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    unique, inverse, counts = np.unique(_edge_keys(edges), return_inverse=True, return_counts=True)
    return edges, counts[inverse], int(unique.size)


def _loops(edges: np.ndarray, uses: np.ndarray) -> list[np.ndarray]:
    nxt = {}
    for a, b in edges[uses == 1]:
        if a in nxt:  # a vertex with two outgoing border edges: not a simple boundary
            raise SurfaceError(f"boundary vertex {a} is non-manifold")
        nxt[int(a)] = int(b)
    loops, seen = [], set()
    for start in list(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        v = nxt[start]
        while v != start:
            if v in seen or v not in nxt:
                raise SurfaceError("boundary edges do not close into simple loops")
            loop.append(v)
            seen.add(v)
            v = nxt[v]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The boundary cycles of a triangle mesh (edges used by exactly one face), as vertex lists."""
    edges, uses, _ = _edges(faces)
    return _loops(edges, uses)


def _topology(faces: np.ndarray) -> tuple[dict, list[np.ndarray]]:
    import igl

    f = np.asarray(faces, dtype=np.int64)
    used = np.unique(f)
    edges, uses, n_edges = _edges(f)
    chi = int(used.size - n_edges + len(f))
    loops = _loops(edges, uses)
    n_comp = int(np.unique(igl.vertex_components(f.astype(np.int32))[used]).size) if len(f) else 0
    genus = (2 * n_comp - chi - len(loops)) // 2
    edge_manifold = bool(igl.is_edge_manifold(f.astype(np.int32)))
    vm = igl.is_vertex_manifold(f.astype(np.int32))
    vertex_manifold = bool(np.all(vm[0] if isinstance(vm, tuple) else vm))
    topo = {"components": n_comp, "euler": chi, "boundary_loops": len(loops), "genus": int(genus),
            "edge_manifold": edge_manifold, "vertex_manifold": vertex_manifold}
    return topo, loops


def mesh_topology(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Components, Euler characteristic, boundary loops, genus and manifoldness of a mesh."""
    return _topology(faces)[0]


def _crop(mask: np.ndarray, margin: int) -> tuple[slice, ...]:
    sl = ndimage.find_objects(mask.astype(np.uint8))[0]
    return tuple(slice(max(s.start - margin, 0), min(s.stop + margin, n)) for s, n in zip(sl, mask.shape))


def extract_wall_surface(
    volume: Volume,
    labels: np.ndarray,
    tissue_fraction: np.ndarray,
    label: int,
    *,
    edge_mm: float | None = None,
    smoothing_steps: int = 6,
) -> tuple[np.ndarray, np.ndarray]:
    """The closed wall surface of one segment: ``(vertices (n, 3) LPS mm, faces (m, 3) int32)``.

    Parameters
    ----------
    edge_mm : float, optional
        Target edge length of the isotropic remeshing; default: the largest voxel spacing.
    smoothing_steps : int
        Taubin smoothing steps (lambda 0.5, mu -0.53) after remeshing.
    """
    import pymeshlab

    mask = labels == label
    if not mask.any():
        raise SurfaceError(f"segment {label} is empty")
    box = _crop(mask, 3)
    seg = mask[box]
    # Topology from the cleaned voxels: marching cubes on the binary mask at a level above
    # 0.5 resolves every ambiguous face and cube by separating the lumen voxels, which is
    # exactly the (6, 26) topology the cleanup guaranteed (marching the continuous field
    # instead lets sub-voxel bridges add handles).
    binary = np.pad(seg.astype(np.float32), 1)
    verts, faces, _, _ = marching_cubes(binary, 0.6, allow_degenerate=False)
    verts = verts - 1 + [s.start for s in box]  # voxel indices (z, y, x) of the full volume
    # Accuracy from the partial-volume model: move each vertex along the tissue-fraction
    # gradient to the 0.5 level of the trilinear field, within a voxel.
    origin = np.array([s.start for s in box])
    verts = _project_to_level(verts - origin, tissue_fraction[box], 0.5) + origin
    spacing = np.array(volume.spacing_mm)
    edge = float(edge_mm) if edge_mm is not None else float(spacing.max())
    ms = pymeshlab.MeshSet()
    # pymeshlab works in millimetres of the grid frame (index times spacing), so lengths are physical.
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=(verts * spacing).astype(np.float64), face_matrix=faces.astype(np.int32)))
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    # Marching cubes on one cleaned binary component gives one closed manifold piece; repair
    # only if the mesh says otherwise (the checks below reject what repair cannot fix).
    first = ms.get_topological_measures()
    if not first["is_mesh_two_manifold"]:
        ms.meshing_repair_non_manifold_edges()
        ms.meshing_repair_non_manifold_vertices()
    if first["connected_components_number"] > 1:
        ms.meshing_remove_connected_component_by_diameter(mincomponentdiag=pymeshlab.PercentageValue(10))
    # One pass of split/collapse/flip/relax: enough to even out marching-cubes slivers (more
    # passes cost seconds per 100k faces and change little).
    ms.meshing_isotropic_explicit_remeshing(iterations=1, targetlen=pymeshlab.PureValue(edge), checksurfdist=False)
    if smoothing_steps > 0:
        ms.apply_coord_taubin_smoothing(lambda_=0.5, mu=-0.53, stepsmoothnum=int(smoothing_steps))
    _repair_spikes(ms)
    topo = ms.get_topological_measures()
    if not (topo["is_mesh_two_manifold"] and topo["connected_components_number"] == 1 and topo["genus"] == 0
            and topo["boundary_edges"] == 0):
        raise SurfaceError(
            f"segment {label}: the closed wall surface is not a genus-0 manifold sphere "
            f"(components {topo['connected_components_number']}, genus {topo['genus']}, "
            f"boundary edges {topo['boundary_edges']}, manifold {topo['is_mesh_two_manifold']})"
        )
    m = ms.current_mesh()
    v = m.vertex_matrix() / spacing
    f = m.face_matrix().astype(np.int32)
    _check_closed_manifold(v * spacing, f, label)
    lps = volume.index_to_lps(v)
    return lps, _normals_into_lumen(lps, f)


def _spike_vertices(
    v_mm: np.ndarray, faces: np.ndarray, max_defect_rad: float = 2.5, fold_cosine: float = -0.9
) -> np.ndarray:
    """Vertices of needles and fins, with their rings (a closed mesh).

    A needle is a vertex whose angle defect ``|2 pi - angle sum|`` exceeds
    2.5 rad (its faces span less than 0.6 of a flat disk, or more than 1.4
    disks); a fin is an edge whose two faces point nearly opposite ways
    (cosine below -0.9). At a mesh resolution of about a voxel no anatomy
    does either (a polyp's neck or a fold's crest stays well inside); where
    remeshing leaves them (a few vertices in a thousand), conformal
    flattening would have to blow the cone up by orders of magnitude.
    """
    v = np.asarray(v_mm, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v)
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    angles = np.empty((len(f), 3))
    for c in range(3):
        a = v[f[:, (c + 1) % 3]] - v[f[:, c]]
        b = v[f[:, (c + 2) % 3]] - v[f[:, c]]
        angles[:, c] = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))
    bad = np.abs(2 * np.pi - np.bincount(f.ravel(), weights=angles.ravel(), minlength=n)) > max_defect_rad
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = _edge_keys(edges)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    same = sorted_key[:-1] == sorted_key[1:]
    fa, fb = order[:-1][same] % len(f), order[1:][same] % len(f)  # the two faces of each interior edge
    folded = np.einsum("ij,ij->i", normal[fa], normal[fb]) < fold_cosine
    bad[f[fa[folded]].ravel()] = True
    bad[f[fb[folded]].ravel()] = True
    ring = np.zeros(n, dtype=bool)
    ring[f[np.any(bad[f], axis=1)].ravel()] = True
    return ring


RELAX_STEPS = 3


def _repair_spikes(ms, rounds: int = 6) -> int:
    """Cut out needles and fold-overs, fill the holes and relax the fill; returns the vertices removed.

    pymeshlab's hole filling (minimum-weight ear cutting, without its slow
    refinement) closes each hole; a cotangent-free Laplacian relaxation of the
    fill and one ring around it then evens it out. Each round catches most
    of what is left; it stops when nothing is, or when a repair would touch
    more than a tenth of the surface (then the topology checks decide).
    """
    import pymeshlab

    before = ms.current_mesh()
    original = (before.vertex_matrix().copy(), before.face_matrix().copy())
    removed = 0
    for _ in range(rounds):
        m = ms.current_mesh()
        bad = _spike_vertices(m.vertex_matrix(), m.face_matrix())
        if not bad.any() or bad.mean() > 0.1:
            break
        removed += int(bad.sum())
        ms.add_mesh(
            pymeshlab.Mesh(
                vertex_matrix=m.vertex_matrix(), face_matrix=m.face_matrix(), v_scalar_array=bad.astype(np.float64)
            )
        )
        ms.compute_selection_by_condition_per_vertex(condselect="(q > 0.5)")
        ms.meshing_remove_selected_vertices()
        ms.meshing_remove_unreferenced_vertices()
        ms.meshing_close_holes(maxholesize=400, selfintersection=False, newfaceselected=True)
        ms.compute_selection_transfer_face_to_vertex(inclusive=True)
        ms.apply_coord_laplacian_smoothing(stepsmoothnum=RELAX_STEPS, cotangentweight=False, selected=True)
    if removed:
        topo = ms.get_topological_measures()
        if topo["connected_components_number"] > 1 or topo["genus"] != 0 or not topo["is_mesh_two_manifold"]:
            # The repair cut something off (it could be a polyp on its stalk) or broke the
            # topology: keep the surface as it was rather than lose wall.
            ms.add_mesh(pymeshlab.Mesh(vertex_matrix=original[0], face_matrix=original[1]))
            return 0
    return removed


def _project_to_level(verts: np.ndarray, field: np.ndarray, level: float, reach: float = 1.0) -> np.ndarray:
    """Move points (voxel index space) along the field's gradient to the nearest crossing of ``level``."""
    from scipy.ndimage import map_coordinates

    f = field.astype(np.float32, copy=False)
    # Central differences of the trilinear field at the points themselves (no full gradient volume).
    grad = np.stack([
        map_coordinates(f, (verts + e).T, order=1, mode="nearest") - map_coordinates(f, (verts - e).T, order=1, mode="nearest")
        for e in np.eye(3) * 0.5
    ], axis=1)
    norm = np.linalg.norm(grad, axis=1, keepdims=True)
    direction = np.where(norm > 1e-6, grad / np.maximum(norm, 1e-6), 0.0)
    steps = np.linspace(-reach, reach, 11)
    samples = np.stack(
        [map_coordinates(f, (verts + s * direction).T, order=1, mode="nearest") for s in steps], axis=1
    ) - level
    # The crossing nearest to the start: between consecutive samples of opposite sign.
    sign_change = np.signbit(samples[:, :-1]) != np.signbit(samples[:, 1:])
    centre = len(steps) // 2
    distance = np.abs(np.arange(len(steps) - 1) + 0.5 - centre)
    score = np.where(sign_change, distance, np.inf)
    k = np.argmin(score, axis=1)
    rows = np.arange(len(k))
    found = np.isfinite(score[rows, k])
    a, b = samples[rows, k], samples[rows, k + 1]
    frac = np.where(np.abs(a - b) > 1e-12, a / (a - b + 1e-30), 0.5)
    offset = steps[k] + frac * (steps[1] - steps[0])
    return verts + np.where(found[:, None], offset[:, None] * direction, 0.0)


def _check_closed_manifold(v_mm: np.ndarray, f: np.ndarray, label: int) -> None:
    import manifold3d

    mesh = manifold3d.Mesh(vert_properties=np.ascontiguousarray(v_mm, dtype=np.float32), tri_verts=np.ascontiguousarray(f, dtype=np.uint32))
    status = manifold3d.Manifold(mesh).status()
    if status != manifold3d.Error.NoError:
        raise SurfaceError(f"segment {label}: manifold3d rejects the closed wall surface ({status})")


def _normals_into_lumen(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Faces of a closed surface around the lumen, counter-clockwise seen from the lumen.

    In patient coordinates (a right-handed frame) a positive signed volume
    means outward normals; the wall's normals should point into the lumen.
    """
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    signed = np.einsum("ij,ij->i", a, np.cross(b, c)).sum()
    return f[:, ::-1].copy() if signed > 0 else f


def open_segment_ends(
    volume: Volume,
    labels: np.ndarray,
    label: int,
    vertices_lps_mm: np.ndarray,
    faces: np.ndarray,
    *,
    cut_mm: float | None = None,
) -> ColonSurface:
    """Cut the two ends off a closed segment surface, leaving a cylinder with two boundary loops.

    The ends are the two geodesically farthest points of the segment's lumen
    (:func:`~.ends.find_segment_ends`); each cap is the part of the
    surface within ``cut_mm`` of its end along the lumen (default: the
    lumen's largest inscribed radius near that end, at least 4 mm).
    """
    try:
        found = find_segment_ends(volume, labels, label)
    except SegmentationError as exc:
        raise SurfaceError(str(exc)) from exc
    coarse, csp, depth = found.mask, found.spacing_mm, found.depth_mm
    (a, b), da, db = found.ends, found.from_a_mm, found.from_b_mm

    # Geodesic distances at the vertices: from the nearest coarse lumen voxel.
    vz = volume.lps_to_index(vertices_lps_mm)
    cidx = np.clip(np.rint((vz - found.origin) / found.factor).astype(np.int64), 0, np.array(coarse.shape) - 1)
    _, nearest = ndimage.distance_transform_edt(~coarse, sampling=csp, return_indices=True)
    ni = nearest[:, cidx[:, 0], cidx[:, 1], cidx[:, 2]]
    # The coarse grid makes these piecewise constant; smoothed over the mesh, their level
    # lines are smooth loops, and the ends are cut exactly along them (no staircase rim,
    # whose sharp teeth the conformal flattening would have to straighten).
    dist_a = _smooth_on_mesh(da[ni[0], ni[1], ni[2]], faces)
    dist_b = _smooth_on_mesh(db[ni[0], ni[1], ni[2]], faces)
    ends = [volume.index_to_lps(found.to_full_index(p)) for p in (a, b)]
    # The caps: near each tip the inscribed radius is small; use the largest one within 20 mm
    # (the region always holds the tip itself).
    radius_a = float(depth[da < 20.0].max())
    radius_b = float(depth[db < 20.0].max())

    tries = [1.0, 1.5, 2.0, 0.7] if cut_mm is None else [cut_mm]
    last_problem = ""
    for scale in tries:
        ca = max(4.0, scale * radius_a) if cut_mm is None else cut_mm
        cb = max(4.0, scale * radius_b) if cut_mm is None else cut_mm
        verts, f, fields = _cut_at_level(vertices_lps_mm, faces, dist_a - ca, [dist_b])
        verts, f, _ = _cut_at_level(verts, f, fields[0] - cb, [])
        f, verts = _largest_component(f, verts)
        try:
            topo, loops = _topology(f)
        except SurfaceError as exc:
            last_problem = str(exc)
            continue
        if len(loops) == 2 and topo["components"] == 1 and topo["genus"] == 0 and topo["edge_manifold"]:
            # Order: the loop nearer the more inferior end first (the rectal side).
            order = [0, 1] if ends[0][2] <= ends[1][2] else [1, 0]
            end_pts = np.array([ends[i] for i in order])
            centres = [verts[l].mean(0) for l in loops]
            if np.linalg.norm(centres[0] - end_pts[0]) > np.linalg.norm(centres[1] - end_pts[0]):
                loops = loops[::-1]
            return ColonSurface(label, verts, f, tuple(loops), end_pts, len(faces))
        last_problem = f"{len(loops)} boundary loops, {topo['components']} components, genus {topo['genus']}"
    raise SurfaceError(f"segment {label}: cutting the ends did not give a cylinder ({last_problem})")


def _smooth_on_mesh(values: np.ndarray, faces: np.ndarray, iterations: int = 30) -> np.ndarray:
    """Jacobi smoothing of a vertex field with uniform weights (half-step, so it never oscillates)."""
    from scipy import sparse

    f = np.asarray(faces, dtype=np.int64)
    n = len(values)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    adj = sparse.coo_matrix((np.ones(2 * i.size), (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()
    degree = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1.0)
    x = np.asarray(values, dtype=np.float64).copy()
    finite = np.isfinite(x)
    x[~finite] = np.nanmax(np.where(finite, x, np.nan)) if finite.any() else 0.0
    for _ in range(iterations):
        x = 0.5 * x + 0.5 * (adj @ x) / degree
    return x


def _cut_at_level(
    vertices: np.ndarray, faces: np.ndarray, level: np.ndarray, carried: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Keep the part of the mesh where ``level >= 0``, splitting the faces the zero line crosses.

    New vertices sit on the crossed edges at the interpolated zero (kept 2 %
    of the edge away from its ends, so that no triangle has zero area; the
    thin ones that remain are harmless to the intrinsic flattening);
    ``carried`` vertex fields are interpolated to them likewise. Orientation is kept.
    """
    f = np.asarray(faces, dtype=np.int64)
    v = np.asarray(vertices, dtype=np.float64)
    keep = level >= 0
    n_kept = keep[f].sum(axis=1)
    whole = f[n_kept == 3]
    mixed = f[(n_kept == 1) | (n_kept == 2)]
    if mixed.size == 0:
        return v, whole, carried
    mk = keep[mixed]
    # Rotate each crossed face so that its odd vertex (the lone kept or lone dropped one) is first.
    odd_kept = mk.sum(axis=1) == 1
    odd_pos = np.where(odd_kept, np.argmax(mk, axis=1), np.argmin(mk, axis=1))
    roll = (odd_pos[:, None] + np.arange(3)) % 3
    r = np.take_along_axis(mixed, roll, axis=1)
    a, b, c = r[:, 0], r[:, 1], r[:, 2]
    # One new vertex per crossed edge (a-b and a-c), shared by the faces on both sides.
    lo = np.minimum(np.r_[a, a], np.r_[b, c])
    hi = np.maximum(np.r_[a, a], np.r_[b, c])
    keys, edge_of = np.unique(lo * len(v) + hi, return_inverse=True)
    e_lo, e_hi = keys // len(v), keys % len(v)
    t = np.clip(level[e_lo] / (level[e_lo] - level[e_hi]), 0.02, 0.98)
    new_v = v[e_lo] + t[:, None] * (v[e_hi] - v[e_lo])
    new_fields = [np.r_[fld, fld[e_lo] + t * (fld[e_hi] - fld[e_lo])] for fld in carried]
    p_ab = len(v) + edge_of[: len(a)]
    p_ac = len(v) + edge_of[len(a):]
    ok = odd_kept  # kept corner a: triangle (a, p_ab, p_ac)
    tri_one = np.stack([a[ok], p_ab[ok], p_ac[ok]], axis=1)
    tk = ~odd_kept  # dropped corner a, kept b and c: quad (p_ab, b, c, p_ac)
    quad = np.r_[
        np.stack([p_ab[tk], b[tk], c[tk]], axis=1),
        np.stack([p_ab[tk], c[tk], p_ac[tk]], axis=1),
    ]
    out_faces = np.concatenate([whole, tri_one, quad])
    return np.concatenate([v, new_v]), out_faces, new_fields


def _largest_component(faces: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import igl

    if len(faces) == 0:
        raise SurfaceError("no faces left after cutting the ends")
    comp = igl.facet_components(faces.astype(np.int32))
    comp = np.asarray(comp[-1] if isinstance(comp, tuple) else comp)  # (count, labels) in libigl 2.6
    biggest = np.argmax(np.bincount(comp))
    f = faces[comp == biggest]
    used, inverse = np.unique(f, return_inverse=True)
    return inverse.reshape(f.shape).astype(np.int32), vertices[used]
