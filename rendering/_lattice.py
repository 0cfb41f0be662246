"""Cartesian cubic (CC), body-centred cubic (BCC) and face-centred cubic (FCC) lattices.

Two views of the same lattices live here:

* :class:`Lattice` is the abstract point set ``{M n : n integer}`` of
  dissertation ch. 1.1, given by its generator matrix ``M`` (cubic cell of
  edge 1). It answers geometric questions: where a site is, which site is
  nearest to a point, which sites form the first, second, third neighbour
  shell.
* The ``fcc_*`` functions implement the FCC specifics of ch. 4.2 exactly as
  written there: the *layered* construction with ``vx = (1, 0, 0)``,
  ``vy = (0, 1, 0)``, ``vz = (0.5, 0.5, sqrt(2)/2)`` (nearest-neighbour
  distance 1), the storage index ``(i, j, k)`` and its position (eq. 4.1),
  the nearest site by the two-layer search (eq. 4.2-4.8), the 12 links and
  neighbours (Table 4.1, the inverse of link ``l`` is ``11 - l``) and the
  closest link (eq. 4.9 and Table 4.2, or the sign trick).

Sampled volumes on these lattices (resampling and reconstruction filters) are
in :mod:`latticecad.rendering._lattice_volume`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = [
    "Lattice",
    "CC",
    "BCC",
    "FCC",
    "LATTICES",
    "FCC_VZ",
    "FCC_LINK_VECTORS",
    "FCC_ROTATION",
    "fcc_site_position",
    "fcc_nearest_site",
    "fcc_neighbour",
    "fcc_inverse_link",
    "fcc_closest_link",
]


@dataclass(frozen=True, eq=False)
class Lattice:
    """A 3-D point lattice ``{generator @ n : n in Z^3}`` (dissertation eq. 1.1).

    Parameters
    ----------
    name : str
        ``"cc"``, ``"bcc"`` or ``"fcc"``.
    generator : (3, 3) ndarray
        Columns are the basis vectors; the cubic cell has edge 1.
    """

    name: str
    generator: np.ndarray

    @cached_property
    def _inverse(self) -> np.ndarray:
        return np.linalg.inv(self.generator)

    @property
    def sites_per_unit_volume(self) -> float:
        """Site density: ``1 / |det M|`` (CC 1, BCC 2, FCC 4 per unit cube)."""
        return float(1.0 / abs(np.linalg.det(self.generator)))

    def site(self, n: np.ndarray) -> np.ndarray:
        """Positions ``(..., 3)`` of the sites with integer coordinates ``n`` ``(..., 3)``."""
        return np.asarray(n, dtype=np.float64) @ self.generator.T

    def lattice_coordinates(self, points: np.ndarray) -> np.ndarray:
        """Real coordinates ``M^-1 p`` of points ``(..., 3)`` in the lattice basis."""
        return np.asarray(points, dtype=np.float64) @ self._inverse.T

    def nearest_site(self, points: np.ndarray) -> np.ndarray:
        """Integer coordinates ``(..., 3)`` of the site nearest to each point.

        Rounds the lattice coordinates, then searches the 27 integer
        neighbours of that guess: for these three well-conditioned bases the
        true nearest site is always among them (checked against brute force
        in the tests). Ties go to the first candidate found.
        """
        pts = _finite_points(points, "points")
        guess = np.rint(self.lattice_coordinates(pts)).astype(np.int64)
        offsets = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
        candidates = guess[..., None, :] + offsets  # (..., 27, 3)
        d2 = ((self.site(candidates) - pts[..., None, :]) ** 2).sum(-1)
        best = np.argmin(d2, axis=-1)
        return np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]

    @cached_property
    def _shells(self) -> list[tuple[float, np.ndarray]]:
        r = 3
        n = np.stack(np.meshgrid(*[np.arange(-r, r + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
        vectors = self.site(n)
        dist = np.linalg.norm(vectors, axis=1)
        order = np.lexsort((n[:, 0], n[:, 1], n[:, 2], np.round(dist, 9)))
        vectors, dist = vectors[order], dist[order]
        shells = []
        for d in np.unique(np.round(dist[dist > 1e-12], 9))[:3]:
            shells.append((float(d), vectors[np.abs(dist - d) < 1e-9]))
        return shells

    def neighbour_offsets(self, shell: int = 1) -> np.ndarray:
        """Vectors ``(n, 3)`` from a site to its neighbours in shell 1, 2 or 3.

        CC: 6, 12, 8 neighbours; BCC: 8, 6, 12; FCC: 12, 6, 24.
        """
        if shell not in (1, 2, 3):
            raise ValueError(f"shell must be 1, 2 or 3, got {shell!r}")
        return self._shells[shell - 1][1].copy()

    def shell_distance(self, shell: int = 1) -> float:
        """Distance from a site to its neighbours in shell 1, 2 or 3."""
        if shell not in (1, 2, 3):
            raise ValueError(f"shell must be 1, 2 or 3, got {shell!r}")
        return self._shells[shell - 1][0]


#: The generator matrices of ch. 1.1 (cubic cell of edge 1).
CC = Lattice("cc", np.eye(3))
BCC = Lattice("bcc", np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 0.5]]))
FCC = Lattice("fcc", np.array([[0.5, 0.0, 0.5], [0.0, 0.5, 0.5], [0.5, 0.5, 0.0]]))
LATTICES = {lat.name: lat for lat in (CC, BCC, FCC)}

# -- FCC, layered construction of ch. 4.2 (nearest-neighbour distance 1) ------

#: Offset of odd layers and layer height: ``vz = (0.5, 0.5, sqrt(2)/2)``.
FCC_VZ = np.array([0.5, 0.5, np.sqrt(2.0) / 2.0])

#: Table 4.1: link vectors l0..l11; ``FCC_LINK_VECTORS[11 - l] == -FCC_LINK_VECTORS[l]``.
FCC_LINK_VECTORS = np.array(
    [
        [1.0, 0.0, 0.0],  # l0  vx
        [0.0, 1.0, 0.0],  # l1  vy
        FCC_VZ * (1, 1, 1),  # l2
        FCC_VZ * (-1, 1, 1),  # l3
        FCC_VZ * (1, -1, 1),  # l4
        FCC_VZ * (-1, -1, 1),  # l5
        FCC_VZ * (1, 1, -1),  # l6
        FCC_VZ * (-1, 1, -1),  # l7
        FCC_VZ * (1, -1, -1),  # l8
        FCC_VZ * (-1, -1, -1),  # l9
        [0.0, -1.0, 0.0],  # l10 -vy
        [-1.0, 0.0, 0.0],  # l11 -vx
    ]
)

# Table 4.1, neighbour column: (di, dj, dk) with the parity term p = k mod 2 added to
# di and dj where the flag is 1.
_NEIGHBOUR_TABLE = np.array(
    [
        # di, dj, dk, add p to i, add p to j
        [1, 0, 0, 0, 0],
        [0, 1, 0, 0, 0],
        [0, 0, 1, 1, 1],
        [-1, 0, 1, 1, 1],
        [0, -1, 1, 1, 1],
        [-1, -1, 1, 1, 1],
        [0, 0, -1, 1, 1],
        [-1, 0, -1, 1, 1],
        [0, -1, -1, 1, 1],
        [-1, -1, -1, 1, 1],
        [0, -1, 0, 0, 0],
        [-1, 0, 0, 0, 0],
    ],
    dtype=np.int64,
)

#: Eq. 4.9: rotation by -pi/4 about z into the x'y'z' frame of Table 4.2.
FCC_ROTATION = np.array(
    [
        [np.sqrt(0.5), -np.sqrt(0.5), 0.0],
        [np.sqrt(0.5), np.sqrt(0.5), 0.0],
        [0.0, 0.0, 1.0],
    ]
)

# Table 4.2: links by projection plane and quadrant. Quadrants run
# counter-clockwise: 0 (+,+), 1 (-,+), 2 (-,-), 3 (+,-) in the plane's (a, b) axes.
_TABLE_4_2 = {
    "x'y'": (0, 1, 11, 10),
    "y'z'": (2, 5, 9, 6),
    "z'x'": (4, 8, 7, 3),
}


def _finite_points(points, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"{name} must end in a dimension of 3, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite; got NaN or Inf in {np.count_nonzero(~np.isfinite(p))} coordinate(s)")
    return p


def fcc_site_position(ijk: np.ndarray) -> np.ndarray:
    """Eq. 4.1: Cartesian position ``(..., 3)`` of layered FCC sites ``(i, j, k)``."""
    ijk = np.asarray(ijk)
    i, j, k = (ijk[..., a].astype(np.float64) for a in range(3))
    parity = np.mod(ijk[..., 2], 2).astype(np.float64)
    return np.stack([i + parity * FCC_VZ[0], j + parity * FCC_VZ[1], k * FCC_VZ[2]], axis=-1)


def fcc_nearest_site(points: np.ndarray) -> np.ndarray:
    """Eq. 4.2-4.8: the layered FCC site ``(i, j, k)`` nearest to each point ``(..., 3)``.

    The two layers below and above the point are searched; on each, the point
    is rounded in that layer's own 2-D grid, and the closer of the two sites
    wins (eq. 4.8: ties go to the upper layer ``k1``).
    """
    p = _finite_points(points, "points")
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    kz = z / FCC_VZ[2]
    k0 = np.floor(kz).astype(np.int64)
    best = None
    best_d2 = None
    for k in (k0, k0 + 1):
        parity = np.mod(k, 2)
        xl = x - parity * FCC_VZ[0]  # eq. 4.2 / 4.5
        yl = y - parity * FCC_VZ[1]
        i = np.floor(xl + 0.5).astype(np.int64)  # eq. 4.3 / 4.6
        j = np.floor(yl + 0.5).astype(np.int64)
        d2 = (xl - i) ** 2 + (yl - j) ** 2 + (kz - k) ** 2 * FCC_VZ[2] ** 2  # eq. 4.4 / 4.7
        site = np.stack([i, j, k], axis=-1)
        if best is None:
            best, best_d2 = site, d2
        else:
            take_upper = ~(best_d2 < d2)  # eq. 4.8
            best = np.where(take_upper[..., None], site, best)
    return best


def fcc_neighbour(ijk: np.ndarray, link: np.ndarray | int) -> np.ndarray:
    """Table 4.1: the neighbour ``(i, j, k)`` of site(s) ``ijk`` along link(s) 0..11."""
    ijk = np.asarray(ijk, dtype=np.int64)
    link = np.asarray(link, dtype=np.int64)
    if np.any((link < 0) | (link > 11)):
        raise ValueError(f"FCC links are numbered 0..11, got {link!r}")
    row = _NEIGHBOUR_TABLE[link]
    parity = np.mod(ijk[..., 2], 2)
    di = row[..., 0] + row[..., 3] * parity
    dj = row[..., 1] + row[..., 4] * parity
    return ijk + np.stack([di, dj, row[..., 2]], axis=-1)


def fcc_inverse_link(link: np.ndarray | int) -> np.ndarray | int:
    """The link pointing back: ``11 - link``."""
    return 11 - link


def _quadrant(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # 0 (+,+), 1 (-,+), 2 (-,-), 3 (+,-)
    neg_a, neg_b = a < 0, b < 0
    return np.where(neg_b, np.where(neg_a, 2, 3), np.where(neg_a, 1, 0))


def fcc_closest_link(directions: np.ndarray, method: str = "projection") -> np.ndarray:
    """The FCC link (0..11) at the smallest angle to each direction ``(..., 3)``.

    Parameters
    ----------
    directions : (..., 3) ndarray
        Direction vectors; they need not be normalised (only signs and dot
        products are used).
    method : {"projection", "sign"}
        ``"projection"``: rotate by eq. 4.9, take the link of each projection
        plane from the quadrant of ``d'`` (Table 4.2) and keep the one with
        the largest dot product. ``"sign"``: the diagonal link in the octant
        of ``d`` (``l[2 + b.x + 2 b.y + 4 b.z]`` with ``b = d < 0``) against
        the in-plane link ``l[(d'.x < 0) + 10 (d'.y < 0)]``.
    """
    d = _finite_points(directions, "directions")
    if np.any(np.all(d == 0, axis=-1)):
        raise ValueError("a zero direction has no closest link")
    dp = d @ FCC_ROTATION.T
    if method == "projection":
        planes = {"x'y'": (dp[..., 0], dp[..., 1]), "y'z'": (dp[..., 1], dp[..., 2]), "z'x'": (dp[..., 2], dp[..., 0])}
        candidates = np.stack(
            [np.asarray(_TABLE_4_2[name])[_quadrant(a, b)] for name, (a, b) in planes.items()], axis=-1
        )
    elif method == "sign":
        b = (d < 0).astype(np.int64)
        diagonal = 2 + b[..., 0] + 2 * b[..., 1] + 4 * b[..., 2]
        in_plane = (dp[..., 0] < 0).astype(np.int64) + 10 * (dp[..., 1] < 0).astype(np.int64)
        candidates = np.stack([in_plane, diagonal], axis=-1)
    else:
        raise ValueError(f"method must be 'projection' or 'sign', got {method!r}")
    dots = np.einsum("...ci,...i->...c", FCC_LINK_VECTORS[candidates], d)
    return np.take_along_axis(candidates, np.argmax(dots, axis=-1)[..., None], axis=-1)[..., 0]
