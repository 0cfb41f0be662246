"""Conformal flattening of a colon segment onto a rectangle (ch. 5.1).

Steps: intrinsic Delaunay flips → Ricci flow to a flat cylinder with
geodesic boundaries → cut along the shortest path between the boundaries →
layout → rotate so the colon runs along ``s`` (from the first boundary, the
rectal end, at ``s = 0``) and the circumference along ``t`` → scale so the
flat area equals the wall area (flat coordinates are then in millimetres on
average; the per-vertex area scale gives the local factor).

The built-in checks (:class:`FlatteningChecks`) say how good the rectangle
is: boundary straightness, the seam mismatch, and the width/height ratio
against the linear harmonic method.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ._mesh import corner_angles, side_lengths, triangle_areas
from ._harmonic import HarmonicCheck, harmonic_cylinder_map
from ._intrinsic import IntrinsicTriangulation, intrinsic_delaunay
from ._layout import _local_corners, layout_disk, seam_copies, shortest_seam
from ._ricci import LaplacianSolver, RicciFlowResult, cylinder_targets, ricci_flow
from .errors import FlatteningError

__all__ = [
    "Distortion",
    "FlattenedColon",
    "FlatteningChecks",
    "flatten_colon",
    "flatten_surface",
    "mesh_distortion",
]


@dataclass(frozen=True)
class FlatteningChecks:
    """How exact the rectangle is.

    Attributes
    ----------
    boundary_straightness : float
        Largest deviation of a boundary vertex from its straight line, over the height.
    seam_mismatch : float
        Largest deviation of a seam vertex's two copies from the common translation, over the height.
    modulus : float
        Width (circumference) / height (length) of the flat cylinder.
    modulus_harmonic : float or None
        The same from the harmonic map and its conjugate (None when not run).
    modulus_relative_difference : float or None
    max_angle_error_rad : float
        The flow's final max |target - angle sum|.
    inverted_faces : int
        Input faces whose flat image (through their vertices' flat positions) is reversed:
        0 on good meshes, a few where a sliver's neighbourhood had to be re-triangulated.
    inverted_flat_faces : int
        Faces of the flat triangulation (``flat_faces``) that are reversed: always 0 for an
        exact layout, so an image rasterised from it has no overlaps.
    """

    boundary_straightness: float
    seam_mismatch: float
    modulus: float
    modulus_harmonic: float | None
    modulus_relative_difference: float | None
    max_angle_error_rad: float
    inverted_faces: int
    inverted_flat_faces: int


@dataclass(frozen=True, eq=False)
class Distortion:
    """Per-face distortion of the flat map against the 3D mesh.

    Attributes
    ----------
    angle_error_rad : (m, 3) float64
        Flat corner angle minus 3D corner angle.
    quasi_conformal : (m,) float64
        sigma_max / sigma_min of each face's linear map (1 is conformal).
    log_area_scale : (m,) float64
        log(flat area / 3D area).
    inverted : (m,) bool
        Faces whose flat image is reversed.
    """

    angle_error_rad: np.ndarray
    quasi_conformal: np.ndarray
    log_area_scale: np.ndarray
    inverted: np.ndarray

    def summary(self) -> dict:
        err = np.abs(self.angle_error_rad)
        return {
            "mean_angle_error_deg": float(np.degrees(err.mean())),
            "max_angle_error_deg": float(np.degrees(err.max())),
            "mean_quasi_conformal": float(self.quasi_conformal.mean()),
            "max_quasi_conformal": float(self.quasi_conformal.max()),
            "area_scale_range_log": float(
                self.log_area_scale.max() - self.log_area_scale.min()
            ),
            "area_scale_p1_p99_log": float(
                np.subtract(*np.percentile(self.log_area_scale, [99, 1]))
            ),
        }


@dataclass(frozen=True, eq=False)
class FlattenedColon:
    """A colon segment mapped conformally onto a ``height_mm × width_mm`` rectangle.

    Attributes
    ----------
    vertices_lps_mm : (n, 3) float64
    faces : (m, 3) int64
        The input mesh, unchanged.
    uv_mm : (n, 2) float64
        Flat coordinates ``(s, t)``: ``s`` in [0, height_mm] along the colon from the
        first boundary, ``t`` in [0, width_mm) around it (periodic).
    face_uv_mm : (m, 3, 2) float64
        Each face's corners with ``t`` unwrapped, so that faces across ``t = 0`` are whole.
    height_mm, width_mm : float
        The rectangle: length along the colon and circumference.
    log_scale : (n,) float64
        log(flat length / wall length) at each vertex (the conformal factor).
    boundary_loops : tuple of two int arrays
        Vertices at ``s = 0`` and ``s = height_mm``.
    seam : (p,) int64
        The vertex path along which the cylinder was cut.
    flat_faces : (k, 3) int64
        The triangulation the flat metric lives on (the input's after intrinsic and
        Ptolemy flips, over the same vertices). Rasterise this one: its faces tile the
        rectangle without overlap; a point's 3D position interpolated over it is a
        chord of the wall, within a fraction of an edge of the surface.
    flat_face_uv_mm : (k, 3, 2) float64
        Its corners' flat coordinates, ``t`` unwrapped per face.
    checks : FlatteningChecks
    distortion : Distortion
    flow : RicciFlowResult
    timings_s : dict
    """

    vertices_lps_mm: np.ndarray
    faces: np.ndarray
    uv_mm: np.ndarray
    face_uv_mm: np.ndarray
    height_mm: float
    width_mm: float
    log_scale: np.ndarray
    boundary_loops: tuple[np.ndarray, np.ndarray]
    seam: np.ndarray
    flat_faces: np.ndarray
    flat_face_uv_mm: np.ndarray
    checks: FlatteningChecks
    distortion: Distortion
    flow: RicciFlowResult
    timings_s: dict = field(default_factory=dict)

    @property
    def wall_area_per_flat_area(self) -> np.ndarray:
        """(n,) mm² of colon wall per mm² of the flat image at each vertex."""
        return np.exp(-2.0 * self.log_scale)


def _check_cylinder(
    tri: IntrinsicTriangulation, loops
) -> tuple[np.ndarray, np.ndarray]:
    """The two boundary loops as arrays, after checking that the mesh is one cylinder bounded by them."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(loops) != 2:
        raise FlatteningError(
            f"a colon segment to flatten needs exactly 2 boundary loops, got {len(loops)}"
        )
    first, second = (np.asarray(loop, dtype=np.int64) for loop in loops)
    if first.size < 3 or second.size < 3:
        raise FlatteningError(
            f"boundary loops need at least 3 vertices, got {first.size} and {second.size}"
        )
    if np.intersect1d(first, second).size:
        raise FlatteningError("the two boundary loops share vertices")
    faces, twin, n = tri.faces, tri.twin, tri.n_vertices
    h = np.arange(twin.size)
    n_edges = int(np.sum(twin > h) + np.sum(twin < 0))
    used = np.unique(faces)
    euler = used.size - n_edges + len(faces)
    if euler != 0:
        raise FlatteningError(
            f"the mesh is not a cylinder: Euler characteristic {euler}, expected 0"
        )
    boundary = np.unique(faces.ravel()[twin < 0])
    given = np.union1d(first, second)
    if boundary.size != given.size or not np.array_equal(boundary, given):
        raise FlatteningError(
            f"the boundary loops given ({given.size} vertices) are not the mesh's boundary ({boundary.size} vertices)"
        )
    tail, head = faces.ravel(), faces[:, [1, 2, 0]].ravel()
    graph = coo_matrix((np.ones(tail.size), (tail, head)), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    if len(np.unique(comp[used])) != 1:
        raise FlatteningError("the mesh has more than one connected component")
    return first, second


def _signed_area(face_uv: np.ndarray) -> np.ndarray:
    e1 = face_uv[:, 1] - face_uv[:, 0]
    e2 = face_uv[:, 2] - face_uv[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _unwrapped(uv: np.ndarray, faces: np.ndarray, width: float) -> np.ndarray:
    """(m, 3, 2) face corners with t shifted by multiples of the width to lie near corner 0's."""
    face_uv = uv[faces].copy()
    t_rel = face_uv[..., 1] - face_uv[:, :1, 1]
    face_uv[..., 1] -= width * np.round(t_rel / width)
    return face_uv


def mesh_distortion(
    vertices_3d: np.ndarray, faces: np.ndarray, face_uv: np.ndarray
) -> Distortion:
    """Angle error, quasi-conformal ratio and log area scale of a flat map, per face."""
    len3 = side_lengths(vertices_3d, faces)
    ang3, _ = corner_angles(len3)
    flat = np.asarray(face_uv, dtype=np.float64)
    len2 = np.linalg.norm(np.roll(flat, -1, axis=1) - flat, axis=2)
    ang2, _ = corner_angles(len2)
    signed2 = _signed_area(flat)
    ang2 = np.where(
        signed2[:, None] > 0, ang2, -ang2
    )  # reversed faces count as badly wrong
    # Linear map from the 3D face (in its own frame) to the flat face.
    p = _local_corners(len3)
    pe = np.stack(
        [p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=2
    )  # (m, 2, 2) columns are edges
    qe = np.stack([flat[:, 1] - flat[:, 0], flat[:, 2] - flat[:, 0]], axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        jac = qe @ np.linalg.inv(pe)
        # Singular values of 2x2 matrices in closed form.
        a, b, c, d = jac[:, 0, 0], jac[:, 0, 1], jac[:, 1, 0], jac[:, 1, 1]
        s1 = np.hypot(a + d, c - b)
        s2 = np.hypot(a - d, c + b)
        smax, smin = 0.5 * (s1 + s2), 0.5 * np.abs(s1 - s2)
        qc = np.where(smin > 0, smax / smin, np.inf)
        log_area = np.log(np.abs(signed2) / triangle_areas(len3))
    return Distortion(ang2 - ang3, qc, log_area, signed2 <= 0)


@dataclass(frozen=True, eq=False)
class _Layout:
    """The flat metric laid out on a rectangle: ``s`` along the colon (0 at the first rim), ``t`` around."""

    uv_mm: np.ndarray  # (n, 2) per input vertex, t wrapped into [0, W)
    width_mm: float
    height_mm: float
    scale: float  # flat metric -> mm, so that the flat area is the wall's
    straightness: float  # the rims' spread in s over the height
    seam_mismatch: float  # how far the seam's copies miss one translation, over the height
    seam: np.ndarray


def _rectangle_layout(flow: RicciFlowResult, vertices, faces, first, second) -> _Layout:
    """Cut the flat cylinder along its shortest seam, lay it out, and turn and scale it onto the rectangle."""
    n = len(vertices)
    seam, seam_halfedges = shortest_seam(flow.faces, flow.lengths, n, first, second)
    _, cut_to_vertex, pos = layout_disk(
        flow.faces, flow.lengths, flow.twin, seam_halfedges
    )
    copies = seam_copies(cut_to_vertex, seam)
    # The circumference translation: the same for every seam vertex, up to which copy is which.
    jumps = pos[copies[:, 1]] - pos[copies[:, 0]]
    jumps[jumps @ jumps[0] < 0] *= -1.0
    translation = jumps.mean(axis=0)
    width = float(np.linalg.norm(translation))
    # Rotate so that the first boundary is at s = 0 and the second at s = H > 0.
    t_axis = translation / width
    s_axis = np.array([t_axis[1], -t_axis[0]])
    loop_a = np.flatnonzero(np.isin(cut_to_vertex, first))
    loop_b = np.flatnonzero(np.isin(cut_to_vertex, second))
    if (pos[loop_b] @ s_axis).mean() < (pos[loop_a] @ s_axis).mean():
        s_axis, t_axis = -s_axis, -t_axis  # a rotation by pi: orientation is kept
    # (s, t) must be a rotation of (x, y): det [s_axis; t_axis] = +1.
    s_c, t_c = pos @ s_axis, pos @ t_axis
    s_a, s_b = s_c[loop_a], s_c[loop_b]
    height = float(s_b.mean() - s_a.mean())
    straightness = float(max(np.ptp(s_a), np.ptp(s_b)) / height)
    mismatch = float(np.linalg.norm(jumps - translation, axis=1).max() / height)
    # Scale so that the flat area equals the wall area.
    area3d = triangle_areas(side_lengths(vertices, faces)).sum()
    area_flat = triangle_areas(flow.lengths).sum()
    scale = float(np.sqrt(area3d / area_flat))
    s_c = (s_c - s_a.mean()) * scale
    t_c = t_c * scale
    height *= scale
    width *= scale
    # Per input vertex: any copy, t wrapped into [0, W).
    uv = np.zeros((n, 2))
    uv[cut_to_vertex, 0] = s_c
    t_wrapped = np.mod(t_c, width)
    uv[cut_to_vertex, 1] = np.where(t_wrapped >= width, 0.0, t_wrapped)  # mod can round up to width
    return _Layout(uv, width, height, scale, straightness, mismatch, seam)


def flatten_surface(
    vertices_lps_mm: np.ndarray,
    faces: np.ndarray,
    boundary_loops,
    *,
    tol_rad: float = 1e-10,
    harmonic_check: bool = True,
    max_iterations: int = 100,
) -> FlattenedColon:
    """Flatten a triangulated cylinder conformally onto a rectangle.

    Parameters
    ----------
    vertices_lps_mm : (n, 3) float
    faces : (m, 3) int
        Oriented so that normals point into the lumen: the flat image then shows the
        wall as seen from inside, ``s`` to the right and ``t`` up.
    boundary_loops : two int arrays
        The two open ends; the first one goes to ``s = 0``.
    tol_rad : float
        The flow's stopping tolerance on the angle sums.
    harmonic_check : bool
        Also compute the width/height ratio by the harmonic method (two more sparse solves).

    Raises
    ------
    FlatteningError
        A mesh that is not a cylinder, degenerate input triangles, or a flow
        that fails; the message says which.
    """
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    vertices = np.asarray(vertices_lps_mm, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    tri: IntrinsicTriangulation = intrinsic_delaunay(vertices, faces)
    first, second = _check_cylinder(tri, boundary_loops)
    n = len(vertices)
    timings["delaunay"] = time.perf_counter() - clock
    clock = time.perf_counter()
    theta = cylinder_targets(n, np.r_[first, second])
    solver = LaplacianSolver(n, int(first[0]))
    flow = ricci_flow(
        tri,
        theta,
        pinned_vertex=int(first[0]),
        tol_rad=tol_rad,
        max_iterations=max_iterations,
        solver=solver,
    )
    timings["ricci_flow"] = time.perf_counter() - clock
    clock = time.perf_counter()
    layout = _rectangle_layout(flow, vertices, faces, first, second)
    uv, width, height = layout.uv_mm, layout.width_mm, layout.height_mm
    face_uv = _unwrapped(uv, faces, width)
    log_scale = flow.log_scale + np.log(layout.scale)
    timings["layout"] = time.perf_counter() - clock
    clock = time.perf_counter()
    distortion = mesh_distortion(vertices, faces, face_uv)
    inverted = int(distortion.inverted.sum())
    flat_face_uv = _unwrapped(uv, flow.faces, width)
    inverted_flat = int(np.sum(_signed_area(flat_face_uv) <= 0))
    modulus = width / height
    harmonic: HarmonicCheck | None = None
    if harmonic_check:
        # Independent of the flow but for the gauge: any function rising by 1 around the colon
        # seeds the periodic harmonic one; the flat t / W is a smooth one.
        around_seed = _unwrapped(uv, tri.faces, width)[..., 1] / width
        harmonic = harmonic_cylinder_map(
            tri.faces, tri.lengths, n, first, second, around_seed, solver=solver
        )
    timings["checks"] = time.perf_counter() - clock
    checks = FlatteningChecks(
        boundary_straightness=layout.straightness,
        seam_mismatch=layout.seam_mismatch,
        modulus=modulus,
        modulus_harmonic=None if harmonic is None else harmonic.modulus_conjugate,
        modulus_relative_difference=None
        if harmonic is None
        else abs(modulus - harmonic.modulus_conjugate) / harmonic.modulus_conjugate,
        max_angle_error_rad=flow.max_angle_error_rad,
        inverted_faces=inverted,
        inverted_flat_faces=inverted_flat,
    )
    return FlattenedColon(
        vertices_lps_mm=vertices,
        faces=faces,
        uv_mm=uv,
        face_uv_mm=face_uv,
        height_mm=height,
        width_mm=width,
        log_scale=log_scale,
        boundary_loops=(first, second),
        seam=layout.seam,
        flat_faces=flow.faces,
        flat_face_uv_mm=flat_face_uv,
        checks=checks,
        distortion=distortion,
        flow=flow,
        timings_s=timings,
    )


class WallSurface(Protocol):
    """What flattening needs from the segmentation: a segment's wall as an open cylinder.

    :class:`latticecad.segmentation.ColonSurface` is one.
    """

    vertices_lps_mm: np.ndarray  # (n, 3)
    faces: np.ndarray  # (m, 3)
    boundary_loops: tuple  # the two rims, the rectal one first


def flatten_colon(
    surface: WallSurface, *, tol_rad: float = 1e-10, harmonic_check: bool = True
) -> FlattenedColon:
    """Flatten a colon wall (a :class:`WallSurface`, e.g. a segmentation ``ColonSurface``; rectal end at ``s = 0``)."""
    return flatten_surface(
        surface.vertices_lps_mm,
        surface.faces,
        surface.boundary_loops,
        tol_rad=tol_rad,
        harmonic_check=harmonic_check,
    )
