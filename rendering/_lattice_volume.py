"""Scalar volumes sampled on CC, BCC and FCC lattices: resampling and reconstruction.

A :class:`LatticeVolume` stores samples the way each lattice is naturally
indexed, and every one of them is a union of shifted rectangular grids, which
is what makes resampling separable and reconstruction simple:

* CC: one grid, ``data[z, y, x]`` with edge ``unit_mm``;
* BCC: two cubic grids of edge ``unit_mm``, the second shifted by half a cell
  on every axis, ``data[s, z, y, x]`` with ``s`` in {0, 1};
* FCC: the layered storage of ch. 4.2.1, ``data[k, j, i]`` with the site at
  eq. 4.1 times ``unit_mm`` (the nearest-neighbour distance). Even layers form
  one rectangular grid, odd layers a second one shifted by ``vz``.

Positions are millimetres in the source volume's *grid frame*: along its index
axes x, y, z from the centre of voxel ``[0, 0, 0]``. ``origin_lps_mm`` and
``direction`` carry them to patient space as in :class:`~.volume.Volume`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import VolumeError
from ._lattice import FCC_VZ
from ._sampling import trilinear
from ._volume import Volume

__all__ = [
    "LatticeVolume",
    "resample_volume",
    "reconstruct",
    "sample_function",
    "equal_count_unit_mm",
    "nearest_neighbour_distance_mm",
    "marschner_lobb",
    "voxelize_mesh",
    "VOXELIZE_WIDTH",
]

_KINDS = ("cc", "bcc", "fcc")
#: Gaussian reconstruction ``exp(-2 r^2)`` (ch. 4.3), r in nearest-neighbour distances,
#: cut off at 2 (weight e^-8 = 3e-4).
GAUSSIAN_CUTOFF = 2.0


@dataclass(frozen=True, eq=False)
class LatticeVolume:
    """Samples on a CC, BCC or FCC lattice with patient geometry.

    Parameters
    ----------
    kind : {"cc", "bcc", "fcc"}
    data : ndarray
        CC ``(z, y, x)``; BCC ``(2, z, y, x)``; FCC layered ``(k, j, i)``.
    unit_mm : float
        CC and BCC: edge of the cubic cell. FCC: nearest-neighbour distance
        (the unit of the layered construction).
    origin_lps_mm, direction
        As in :class:`~.volume.Volume`; site ``(0, 0, 0)`` sits at the origin.
    """

    kind: str
    data: np.ndarray
    unit_mm: float
    origin_lps_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise VolumeError(f"lattice kind must be one of {_KINDS}, got {self.kind!r}")
        want = 4 if self.kind == "bcc" else 3
        if self.data.ndim != want or (self.kind == "bcc" and self.data.shape[0] != 2):
            raise VolumeError(f"{self.kind} data must be {'(2, z, y, x)' if want == 4 else '3-D'}, got {self.data.shape}")
        if not (np.isfinite(self.unit_mm) and self.unit_mm > 0):
            raise VolumeError(f"unit_mm must be finite and positive, got {self.unit_mm!r}")

    @property
    def n_sites(self) -> int:
        return int(self.data.size)

    @property
    def cc_equivalent_spacing_mm(self) -> float:
        """The spacing of a CC grid with as many sites per mm^3 (see :func:`equal_count_unit_mm`)."""
        return float(self.unit_mm / {"cc": 1.0, "bcc": 2 ** (1 / 3), "fcc": 2 ** (1 / 6)}[self.kind])

    def extent_mm(self) -> np.ndarray:
        """Grid-frame ``(x, y, z)`` of the farthest site along each axis (the lattice's box is ``[0, extent]``)."""
        return np.max([offset + (np.array(v.shape[::-1]) - 1) * step for offset, step, v in self.sub_grids()], axis=0)

    def sub_grids(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """``(offset_mm (x, y, z), step_mm (x, y, z), values (z, y, x))`` for each rectangular sub-grid."""
        u = self.unit_mm
        if self.kind == "cc":
            return [(np.zeros(3), np.full(3, u), self.data)]
        if self.kind == "bcc":
            return [(np.zeros(3), np.full(3, u), self.data[0]), (np.full(3, u / 2), np.full(3, u), self.data[1])]
        step = np.array([1.0, 1.0, 2 * FCC_VZ[2]]) * u
        return [(np.zeros(3), step, self.data[0::2]), (FCC_VZ * u, step, self.data[1::2])]

    def site_positions_mm(self) -> np.ndarray:
        """Grid-frame positions ``(n_sites, 3)`` of all sites, sub-grid by sub-grid."""
        out = []
        for offset, step, values in self.sub_grids():
            nz, ny, nx = values.shape
            z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
            out.append(offset + np.stack([x, y, z], -1).reshape(-1, 3) * step)
        return np.concatenate(out)

    def sample_values(self) -> np.ndarray:
        """Values in the order of :meth:`site_positions_mm`."""
        return np.concatenate([v.reshape(-1) for _, _, v in self.sub_grids()])


def nearest_neighbour_distance_mm(kind: str, unit_mm: float) -> float:
    """Distance between nearest sites: CC ``a``, BCC ``a sqrt(3)/2``, FCC ``unit`` (layered)."""
    return {"cc": 1.0, "bcc": np.sqrt(3) / 2, "fcc": 1.0}[kind] * unit_mm


def equal_count_unit_mm(kind: str, spacing_mm: float) -> float:
    """Lattice unit giving as many sites per mm^3 as a CC grid of ``spacing_mm``.

    CC ``1/a^3``, BCC ``2/a^3``, FCC (layered, unit = neighbour distance) ``sqrt(2)/d^3``.
    """
    return spacing_mm * {"cc": 1.0, "bcc": 2 ** (1 / 3), "fcc": 2 ** (1 / 6)}[kind]


def _axis_weights(targets_vox: np.ndarray, n: int, filter: str, lobes: int) -> np.ndarray:
    """Dense 1-D resampling matrix ``(len(targets), n)``; borders replicate the edge sample."""
    w = np.zeros((targets_vox.size, n))
    rows = np.arange(targets_vox.size)
    base = np.floor(targets_vox).astype(np.int64)
    reach = 1 if filter == "trilinear" else lobes
    for o in range(-reach + 1, reach + 1):
        src = base + o
        x = targets_vox - src
        if filter == "trilinear":
            k = np.clip(1 - np.abs(x), 0, None)
        else:  # Lanczos-windowed sinc
            k = np.where(np.abs(x) < lobes, np.sinc(x) * np.sinc(x / lobes), 0.0)
        np.add.at(w, (rows, np.clip(src, 0, n - 1)), k)
    return w / w.sum(axis=1, keepdims=True)


def resample_volume(
    volume: Volume,
    kind: str,
    *,
    unit_mm: float | None = None,
    filter: str = "sinc",
    sinc_lobes: int = 3,
) -> LatticeVolume:
    """Resample a CC :class:`~.volume.Volume` onto a CC, BCC or FCC lattice (ch. 4.6).

    Parameters
    ----------
    volume : Volume
        The source; its box (first to last voxel centre) is covered.
    kind : {"cc", "bcc", "fcc"}
    unit_mm : float, optional
        Lattice unit (see :class:`LatticeVolume`). Defaults to the unit that
        keeps the sample count of the source (:func:`equal_count_unit_mm` of
        the geometric-mean spacing).
    filter : {"sinc", "trilinear"}
        Separable Lanczos-windowed sinc with ``sinc_lobes`` lobes (the
        dissertation's windowed sinc), or trilinear. Rows are normalised so a
        constant volume stays constant. The filter interpolates at the source
        resolution; it does not low-pass for coarser targets.
    """
    if kind not in _KINDS:
        raise VolumeError(f"lattice kind must be one of {_KINDS}, got {kind!r}")
    if filter not in ("sinc", "trilinear"):
        raise VolumeError(f"filter must be 'sinc' or 'trilinear', got {filter!r}")
    data = np.asarray(volume.data, dtype=np.float64)
    if not np.all(np.isfinite(data)):
        raise VolumeError("cannot resample a volume holding NaN or Inf values")
    spacing_xyz = np.array(volume.spacing_mm[::-1])
    if unit_mm is None:
        unit_mm = equal_count_unit_mm(kind, float(np.prod(spacing_xyz) ** (1 / 3)))
    extent_xyz = (np.array(volume.shape[::-1]) - 1) * spacing_xyz
    grids = []
    for axes in _sub_grid_axes(kind, float(unit_mm), extent_xyz):
        sampled = data
        # Apply the 1-D matrices along z, y, x in turn (arrays are (z, y, x)).
        for axis_zyx, axis_xyz in ((0, 2), (1, 1), (2, 0)):
            w = _axis_weights(axes[axis_xyz] / spacing_xyz[axis_xyz], data.shape[axis_zyx], filter, sinc_lobes)
            sampled = np.moveaxis(np.tensordot(w, sampled, axes=([1], [axis_zyx])), 0, axis_zyx)
        grids.append(sampled)
    return _assemble(kind, grids, float(unit_mm), volume.origin_lps_mm, volume.direction)


def _sub_grid_axes(kind: str, unit_mm: float, extent_xyz: np.ndarray) -> list[list[np.ndarray]]:
    """Per sub-grid, the site coordinates (mm) along x, y and z inside ``[0, extent]``."""
    template = LatticeVolume(kind, np.zeros((2, 1, 1, 1) if kind == "bcc" else (1, 1, 1)), unit_mm)
    out = []
    for offset, step, _ in template.sub_grids():
        counts = np.maximum(np.floor((extent_xyz - offset) / step + 1e-9).astype(int) + 1, 1)
        out.append([offset[a] + np.arange(counts[a]) * step[a] for a in range(3)])
    return out


def _assemble(kind: str, grids: list[np.ndarray], unit_mm: float, origin, direction) -> LatticeVolume:
    """Pack per-sub-grid arrays into the lattice's storage (trimming to a common size)."""
    if kind == "cc":
        out = grids[0]
    elif kind == "bcc":
        shape = np.minimum(grids[0].shape, grids[1].shape)
        out = np.stack([g[: shape[0], : shape[1], : shape[2]] for g in grids])
    else:
        even, odd = grids
        nk = even.shape[0] + odd.shape[0]
        ny, nx = min(even.shape[1], odd.shape[1]), min(even.shape[2], odd.shape[2])
        out = np.empty((nk, ny, nx))
        out[0::2] = even[:, :ny, :nx]
        out[1::2] = odd[: nk // 2, :ny, :nx]
    return LatticeVolume(kind, out, unit_mm, origin, direction)


def sample_function(kind: str, extent_mm: tuple[float, float, float], unit_mm: float, function) -> LatticeVolume:
    """Sample ``function(points (..., 3) x y z mm) -> values`` exactly at the sites of a lattice.

    The lattice covers the box ``[0, extent_mm]`` (x, y, z) of its grid frame;
    use it to compare lattices and filters on analytic signals.
    """
    if kind not in _KINDS:
        raise VolumeError(f"lattice kind must be one of {_KINDS}, got {kind!r}")
    grids = []
    for ax, ay, az in _sub_grid_axes(kind, float(unit_mm), np.asarray(extent_mm, dtype=np.float64)):
        z, y, x = np.meshgrid(az, ay, ax, indexing="ij")
        grids.append(np.asarray(function(np.stack([x, y, z], -1)), dtype=np.float64))
    return _assemble(kind, grids, float(unit_mm), (0.0, 0.0, 0.0), np.eye(3))


def reconstruct(lattice_volume: LatticeVolume, points_mm: np.ndarray, *, filter: str = "gaussian") -> np.ndarray:
    """Reconstruct the continuous field at grid-frame points ``(..., 3)`` (mm, x y z).

    Parameters
    ----------
    filter : {"gaussian", "linear", "box", "delaunay", "trilinear"}
        ``"gaussian"``: ``exp(-2 r^2)`` with ``r`` in nearest-neighbour
        distances (ch. 4.3), over all sites within 2 of them, normalised by
        the sum of weights (so constants are reproduced exactly; the filter
        is not interpolating). ``"linear"``: the mean of trilinear
        interpolation on each of the lattice's rectangular sub-grids (one on
        CC, two on BCC and FCC), each clamped to its grid: Csebfalvi's
        interleaved-grid reconstruction with linear B-splines (the DC-spline
        without its discrete prefilter). It reproduces linear fields exactly,
        costs 8 samples a sub-grid and, unlike the Gaussian, keeps detail at
        a sub-grid's resolution. ``"box"``: the lattice's linear box spline,
        interpolating: on CC the tensor-product one (trilinear); on BCC the
        four-direction linear box spline of Entezari et al. (2004), linear on
        each tetrahedron of the lattice's Delaunay tessellation (an edge of
        one cubic sub-grid and the perpendicular edge of the other), so 4
        sites a sample (:func:`_bcc_box`); not built for FCC (its
        six-direction box spline, Kim et al. 2008, is of higher degree).
        ``"delaunay"`` (FCC): linear on the FCC lattice's Delaunay cells, its
        regular tetrahedra and octahedra (:func:`fcc_delaunay_cell`: an
        octahedron's interpolant is linear on each octant, so no diagonal is
        chosen), interpolating, 4 or 6 sites a sample, each index clamped to its
        sub-grid. ``"trilinear"``: CC only, clamped to the grid.
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    flat = pts.reshape(-1, 3)
    lv = lattice_volume
    if filter == "trilinear":
        if lv.kind != "cc":
            raise VolumeError(f"trilinear reconstruction is defined on the CC lattice, not {lv.kind!r}")
        return trilinear(np.asarray(lv.data, np.float64), flat / lv.unit_mm).reshape(pts.shape[:-1])
    if filter == "box":
        if lv.kind == "cc":
            return trilinear(np.asarray(lv.data, np.float64), flat / lv.unit_mm).reshape(pts.shape[:-1])
        if lv.kind == "bcc":
            return _bcc_box(lv, flat).reshape(pts.shape[:-1])
        raise VolumeError("the box-spline reconstruction is built for the CC and BCC lattices; for FCC use "
                          "'linear' or 'gaussian'")  # fmt: skip
    if filter == "delaunay":
        if lv.kind != "fcc":
            raise VolumeError(f"the Delaunay reconstruction is built for the FCC lattice, not {lv.kind!r} (on BCC "
                              "the 'box' spline is linear on its Delaunay tetrahedra; on CC use 'linear')")  # fmt: skip
        if lv.data.shape[0] < 2:
            raise VolumeError(f"the Delaunay reconstruction needs at least two FCC layers (one of each parity); "
                              f"this lattice has {lv.data.shape[0]}")  # fmt: skip
        return _fcc_delaunay(lv, flat).reshape(pts.shape[:-1])
    if filter == "linear":
        grids = lv.sub_grids()
        out = sum(trilinear(np.asarray(v, np.float64), (flat - offset) / step) for offset, step, v in grids)
        return (out / len(grids)).reshape(pts.shape[:-1])
    if filter != "gaussian":
        raise VolumeError(f"filter must be 'gaussian', 'linear', 'box', 'delaunay' or 'trilinear', got {filter!r}")
    nn = nearest_neighbour_distance_mm(lv.kind, lv.unit_mm)
    acc = np.zeros(len(flat))
    wsum = np.zeros(len(flat))
    for offset, step, values in lv.sub_grids():
        values = np.asarray(values, np.float64)
        shape_xyz = np.array(values.shape[::-1])
        u = (flat - offset) / step
        base = np.floor(u).astype(np.int64)
        reach = np.ceil(GAUSSIAN_CUTOFF * nn / step).astype(int)
        for oz in range(-reach[2] + 1, reach[2] + 1):
            for oy in range(-reach[1] + 1, reach[1] + 1):
                for ox in range(-reach[0] + 1, reach[0] + 1):
                    idx = base + (ox, oy, oz)
                    inside = np.all((idx >= 0) & (idx < shape_xyz), axis=1)
                    r2 = (((offset + idx * step) - flat) ** 2).sum(1) / nn**2
                    w = np.where(inside & (r2 <= GAUSSIAN_CUTOFF**2), np.exp(-2 * r2), 0.0)
                    cl = np.clip(idx, 0, shape_xyz - 1)
                    acc += w * values[cl[:, 2], cl[:, 1], cl[:, 0]]
                    wsum += w
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(wsum > 0, acc / wsum, np.nan)
    return out.reshape(pts.shape[:-1])


def bcc_box_tetrahedron(t: np.ndarray):
    """The Delaunay tetrahedron of the BCC lattice that holds each point, and its barycentric weights.

    ``t`` (n, 3) is the position relative to the odd site at the centre of the even cube that holds it,
    in half cells (each component in [-1, 1]). With the axes ordered by ``|t|`` (a, b, c) and ``a``,
    ``b`` turned to point at ``t``, the tetrahedron is the odd edge from the centre ``O1`` to the next
    centre across face ``a`` (``O2 = O1 + 2 e_a``) and the even edge ``O1 + e_a + e_b -+ e_c`` of that
    face; with ``x, y, z = |t_a|, |t_b|, t_c`` its weights are ``1 - (x + y)/2``, ``(x - y)/2``,
    ``(y - z)/2`` and ``(y + z)/2``. Returns the four vertices' offsets from ``O1`` (n, 4, 3, in half
    cells) and their weights (n, 4).
    """
    n = len(t)
    order = np.argsort(-np.abs(t), axis=1, kind="stable")
    rows = np.arange(n)
    a, b, c = order[:, 0], order[:, 1], order[:, 2]
    sa = np.where(t[rows, a] >= 0, 1.0, -1.0)
    sb = np.where(t[rows, b] >= 0, 1.0, -1.0)
    x, y, z = np.abs(t[rows, a]), np.abs(t[rows, b]), t[rows, c]
    offsets = np.zeros((n, 4, 3))
    offsets[rows, 1, a] = 2 * sa
    for k, sc in ((2, -1.0), (3, 1.0)):
        offsets[rows, k, a] = sa
        offsets[rows, k, b] = sb
        offsets[rows, k, c] = sc
    weights = np.stack([1 - (x + y) / 2, (x - y) / 2, (y - z) / 2, (y + z) / 2], axis=1)
    return offsets, weights


def _bcc_box(lv: LatticeVolume, flat_mm: np.ndarray) -> np.ndarray:
    """The BCC linear box spline at grid-frame points (n, 3) in mm (see :func:`reconstruct`), each
    site index clamped to its sub-grid as trilinear interpolation clamps."""
    h = flat_mm / (lv.unit_mm / 2)  # half cells: even sites at even coordinates, odd ones at odd
    centre = 2 * np.floor(h / 2) + 1
    offsets, weights = bcc_box_tetrahedron(h - centre)
    sites = centre[:, None, :] + offsets  # (n, 4, 3) half-cell coordinates, x y z
    out = np.zeros(len(h))
    for s in (0, 1):  # sub-grid 0 at even coordinates, 1 at odd
        grid = np.asarray(lv.data[s], np.float64)
        idx = np.floor((sites - s) / 2 + 0.5).astype(np.int64)
        for axis, n in enumerate(grid.shape[::-1]):
            np.clip(idx[..., axis], 0, n - 1, out=idx[..., axis])
        values = grid[idx[..., 2], idx[..., 1], idx[..., 0]]
        mine = (np.round(sites[..., 0]) % 2) == s
        out += np.sum(np.where(mine, weights * values, 0.0), axis=1)
    return out


def fcc_delaunay_cell(f: np.ndarray, parity: np.ndarray):
    """The Delaunay cell of the FCC lattice ``{(a, b, c) in Z^3 : a + b + c even}`` that holds each point,
    its sites and their weights.

    ``f`` (n, 3) is the position in its unit cube (in [0, 1)), ``parity`` (n,) that of the cube's first
    corner's coordinate sum. The cube's corners of the other parity are not sites: around each lies
    (within L1 distance 1) the part of the octahedron centred on it, and what is left is the regular
    tetrahedron of the four sites. In the tetrahedron the weights are barycentric: site ``s`` has
    ``(|f - s'|_1 - 1) / 2`` with ``s'`` the corner opposite it. In the octahedron centred on ``q``,
    with ``d = f - q``, vertex ``q + s e_a`` has ``max(s d_a, 0) + (1 - |d|_1) / 6``: linear on each of
    its eight octants, the barycentric weights on its faces (so continuous with the tetrahedra), and
    exact for linear fields, without choosing a diagonal to split it along. Returns the six sites'
    offsets from the cube's first corner (n, 6, 3; the tetrahedron's two spare ones at weight 0) and
    the weights (n, 6).
    """
    n = len(f)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
    odd = (corners.sum(axis=1) % 2 == 1)
    # Per point, the four corners that are not sites, and the L1 distance to each.
    holes = np.where(parity[:, None, None] == 0, corners[odd][None], corners[~odd][None])  # (n, 4, 3)
    dist = np.abs(f[:, None, :] - holes).sum(axis=2)
    near = np.argmin(dist, axis=1)
    rows = np.arange(n)
    inside = dist[rows, near] < 1.0
    offsets = np.zeros((n, 6, 3))
    weights = np.zeros((n, 6))
    # The tetrahedron: each site is the corner opposite a hole.
    t = ~inside
    offsets[t, :4] = 1.0 - holes[t]
    weights[t, :4] = (dist[t] - 1.0) / 2.0
    # The octahedron around the nearest hole.
    q = holes[rows, near][inside]
    d = f[inside] - q
    rest = (1.0 - np.abs(d).sum(axis=1)) / 6.0
    for a in range(3):
        for k, sign in ((2 * a, 1.0), (2 * a + 1, -1.0)):
            offsets[inside, k] = q
            offsets[inside, k, a] += sign
            weights[inside, k] = np.maximum(sign * d[:, a], 0.0) + rest
    return offsets, weights


def _fcc_sites(lv: LatticeVolume, abc: np.ndarray) -> np.ndarray:
    """Values of FCC sites given in the cubic frame ``(a, b, c) = (x + y, x - y, sqrt(2) z)`` of the
    layered lattice (integers, a + b + c even): layer ``c``, its parity the sub-grid, each index clamped
    to that sub-grid as the ``"linear"`` reconstruction clamps (a site beyond the lattice reads the
    nearest one of its own sub-grid)."""
    grids = lv.sub_grids()
    a, b, c = (np.rint(abc[..., i]).astype(np.int64) for i in range(3))
    par = c % 2  # the sub-grid: even layers, odd layers (offset by half a diagonal)
    out = np.empty(abc.shape[:-1])
    for p in (0, 1):
        sel = par == p
        values = np.asarray(grids[p][2], np.float64)
        nz, ny, nx = values.shape
        k = np.clip((c[sel] - p) // 2, 0, nz - 1)
        i = np.clip((a[sel] + b[sel] - p) // 2, 0, nx - 1)
        j = np.clip((a[sel] - b[sel] - p) // 2, 0, ny - 1)
        out[sel] = values[k, j, i]
    return out


def _fcc_delaunay(lv: LatticeVolume, flat_mm: np.ndarray) -> np.ndarray:
    """The FCC lattice's linear interpolation on its Delaunay cells at grid-frame points (n, 3) in mm (see
    :func:`fcc_delaunay_cell` and :func:`reconstruct`)."""
    x, y, z = (flat_mm / lv.unit_mm).T
    abc = np.stack([x + y, x - y, np.sqrt(2.0) * z], axis=1)
    corner = np.floor(abc)
    offsets, weights = fcc_delaunay_cell(abc - corner, corner.sum(axis=1).astype(np.int64) % 2)
    values = _fcc_sites(lv, corner[:, None, :] + offsets)
    return np.sum(weights * values, axis=1)


#: Eq. 4.16's box filter width in lattice units: 2 sqrt(3) on CC (Huang et al.), 2 on FCC (the dissertation).
VOXELIZE_WIDTH = {"cc": 2.0 * np.sqrt(3.0), "fcc": 2.0}


def voxelize_mesh(vertices_lps_mm, faces, kind: str, unit_mm: float, *, width: float | None = None) -> LatticeVolume:
    """A closed triangle mesh as densities on a CC or FCC lattice by eq. 4.16's oriented box filter.

    Each site's density comes from its signed distance ``d`` to the surface (negative inside, by the
    winding number: libigl): 1 where ``d < -W``, 0 where ``d > W``, ``0.5 (1 - d / W)`` between, ``W``
    the filter's width in lattice units (:data:`VOXELIZE_WIDTH`: 2 on FCC, 2 sqrt(3) on CC). The interior
    needs no seed growing: the sign says it. The lattice covers the mesh's box and ``W`` plus a unit around
    it, in the mesh's LPS frame (identity direction).

    Raises
    ------
    VolumeError
        For no triangles, faces naming no vertex, non-finite vertices, or a lattice kind other than CC/FCC.
    """
    import igl

    if kind not in VOXELIZE_WIDTH:
        raise VolumeError(f"meshes are voxelised onto the CC or FCC lattice, not {kind!r}")
    v = np.asarray(vertices_lps_mm, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
        raise VolumeError(f"vertices must be finite (n, 3) LPS mm, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise VolumeError(f"faces must be (m, 3) vertex indices with m >= 1, got shape {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise VolumeError(f"faces name vertices {f.min()}..{f.max()}; the mesh has {len(v)}")
    if not (np.isfinite(unit_mm) and unit_mm > 0):
        raise VolumeError(f"unit_mm must be finite and positive, got {unit_mm!r}")
    w = VOXELIZE_WIDTH[kind] if width is None else float(width)
    if not (np.isfinite(w) and w > 0):
        raise VolumeError(f"width must be finite and positive, got {width!r}")
    # Degenerate triangles (zero area) carry no surface: left out, the distance is the rest's.
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    f = f[area > 1e-12 * max(float(np.ptp(v, axis=0).max()) ** 2, 1e-300)]
    if len(f) == 0:
        raise VolumeError("every triangle of the mesh is degenerate (zero area)")
    margin = (w + 1.0) * unit_mm
    origin = v.min(axis=0) - margin
    extent = v.max(axis=0) + margin - origin

    def density(points_mm):
        flat = points_mm.reshape(-1, 3) + origin
        d = igl.signed_distance(flat, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER)[0] / unit_mm
        return np.clip(0.5 * (1.0 - d / w), 0.0, 1.0).reshape(points_mm.shape[:-1])

    lv = sample_function(kind, tuple(extent), float(unit_mm), density)
    return LatticeVolume(kind, lv.data, lv.unit_mm, tuple(float(c) for c in origin), np.eye(3))


def marschner_lobb(points: np.ndarray, f_m: float = 6.0, alpha: float = 0.25) -> np.ndarray:
    """The Marschner-Lobb test signal on ``[-1, 1]^3`` (values in [0, 1]), points ``(..., 3)`` x y z."""
    p = np.asarray(points, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    rho_r = np.cos(2 * np.pi * f_m * np.cos(np.pi * np.hypot(x, y) / 2))
    return (1 - np.sin(np.pi * z / 2) + alpha * (1 + rho_r)) / (2 * (1 + alpha))
