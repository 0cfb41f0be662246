"""Discrete surface Ricci flow in the vertex-scaling form (discrete Yamabe flow, CETM).

The metric is scaled at each vertex: an edge ``ij`` of length ``l_ij`` gets
``l_ij exp((u_i + u_j) / 2)``, a discrete conformal change (Luo 2004;
Springborn, Schröder and Pinkall 2008, "Conformal equivalence of triangle
meshes"). Unlike tangential circle packing (the dissertation's circle-packing
metric), it represents any triangulation exactly, slivers and obtuse
triangles included. The angle sums reach their targets ``Θ`` at the unique
minimum of the convex energy (SSP 2008, eq. 9)

    E(u) = Σ_T [ Σ_k (α_k - π/2) λ_k + 2 Л(α_k) ] + Σ_i Θ_i u_i,
    λ_k = 2 log l_k + u_a + u_b  (side k from a to b),

whose gradient is ``Θ_i - Σ θ_i`` (target minus angle sum) and whose Hessian
is the cotangent Laplacian of the current metric. Newton's method with an
Armijo line search on ``E`` itself finds it; triangles that break the
triangle inequality on the way get angles (π, 0, 0), the continuous extension
that keeps ``E`` convex (Bobenko, Pinkall and Springborn 2015), and must all
be proper again at the solution.

``E`` is unchanged by adding a constant to ``u`` when the targets sum to the
Gauss-Bonnet total, so one vertex is pinned at ``u = 0``.

Between Newton steps the triangulation is kept Delaunay in the current
metric by Ptolemy flips (Gillespie, Springborn and Crane 2021), which keep
the discrete conformal class: without them a fixed triangulation often
cannot realise the flat metric (triangles end degenerate), as on jittered
or marching-cubes meshes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.linalg import splu

from ._mesh import corner_angles, cotan_laplacian, cotangents, lobachevsky, vertex_angle_sums
from ._intrinsic import IntrinsicTriangulation, flip_to_delaunay, non_delaunay_edges
from .errors import FlatteningError

# Largest change of a conformal factor per Newton step (lengths change by at most e^2): the
# first steps on a mesh with near-cusps would otherwise overshoot into metrics that take
# many Ptolemy flips and steps to come back from.
MAX_STEP = 2.0

__all__ = ["LaplacianSolver", "RicciFlowResult", "cylinder_targets", "ricci_flow"]


@dataclass(frozen=True, eq=False)
class RicciFlowResult:
    """The flat metric found by the flow.

    Attributes
    ----------
    log_scale : (n,) float64
        The conformal factor ``u`` per vertex (lengths scale by ``exp((u_i + u_j) / 2)``).
    lengths : (m, 3) float64
        The flat side lengths, for the triangulation's faces.
    iterations : int
        Newton steps taken.
    max_angle_error_rad : float
        max |Θ_i - Σ θ_i| at the solution.
    history_rad : tuple of float
        The same before each step (the first entry is the input mesh's).
    min_angle_rad : float
        The smallest corner angle of the flat metric.
    factorizations : int
        Sparse factorizations done (the other steps reuse one as a preconditioner).
    faces : (m, 3) int64
        The triangulation of the flat metric (the input's, changed by ``flips`` Ptolemy flips).
    twin : (3 m,) int64
        Its half-edge twins.
    flips : int
        Ptolemy flips made during the flow.
    """

    log_scale: np.ndarray
    lengths: np.ndarray
    iterations: int
    max_angle_error_rad: float
    history_rad: tuple[float, ...]
    min_angle_rad: float
    factorizations: int
    faces: np.ndarray
    twin: np.ndarray
    flips: int


def cylinder_targets(n_vertices: int, boundary_vertices: np.ndarray) -> np.ndarray:
    """Angle-sum targets of a flat cylinder with geodesic boundaries: 2π inside, π on the boundary."""
    theta = np.full(n_vertices, 2.0 * np.pi)
    theta[np.asarray(boundary_vertices, dtype=np.int64)] = np.pi
    return theta


def scaled_lengths(faces: np.ndarray, lengths: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Side lengths ``l_ij exp((u_i + u_j) / 2)``."""
    return lengths * np.exp(0.5 * (u[faces] + u[faces[:, [1, 2, 0]]]))


def _energy(
    faces: np.ndarray, log_len0: np.ndarray, u: np.ndarray, theta: np.ndarray
) -> tuple[float, float]:
    """E(u) and a bound on its rounding error."""
    f = faces
    lam = 2.0 * log_len0 + u[f] + u[f[:, [1, 2, 0]]]  # λ of sides 0, 1, 2
    angles, _ = corner_angles(np.exp(0.5 * lam))
    opposite = angles[:, [2, 0, 1]]  # angle opposite side k sits at corner k + 2
    terms = (opposite - 0.5 * np.pi) * lam + 2.0 * lobachevsky(opposite)
    vertex_terms = theta * u
    total = float(terms.sum() + vertex_terms.sum())
    scale = float(np.abs(terms).sum() + np.abs(vertex_terms).sum())
    return total, 64.0 * np.finfo(float).eps * scale


def _gradient(
    faces: np.ndarray, lengths: np.ndarray, theta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    angles, degenerate = corner_angles(lengths)
    return theta - vertex_angle_sums(faces, angles, len(theta)), degenerate


class LaplacianSolver:
    """Solves ``L x = b`` for cotangent Laplacians of one mesh, one vertex pinned at 0.

    The first matrix is factored; later ones (the Newton steps' Hessians) are
    solved by conjugate gradients preconditioned with the latest
    factorization. Between Newton steps the Hessian changes little, so a few
    iterations, each two triangular solves, replace a new factorization; it
    refactors only when they do not suffice. The first matrix's factorization
    is kept: solving with that matrix again (the harmonic check's Laplacian
    is the flow's first Hessian) is a direct solve.
    """

    def __init__(self, n_vertices: int, pinned_vertex: int, max_pcg: int = 12):
        self.free = np.setdiff1d(np.arange(n_vertices), [pinned_vertex])
        self.pinned_vertex = pinned_vertex
        self.lu = None
        self.first: tuple[sp.csc_matrix, object] | None = None
        self.max_pcg = max_pcg
        self.factorizations = 0
        self.pcg_iterations = 0

    def _factor(self, h: sp.csc_matrix) -> None:
        self.lu = splu(
            h,
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
        self.factorizations += 1
        if self.first is None:
            self.first = (h, self.lu)

    def _is_first(self, h: sp.csc_matrix) -> bool:
        if self.first is None:
            return False
        h0 = self.first[0]
        return (
            h.nnz == h0.nnz
            and np.array_equal(h.indptr, h0.indptr)
            and np.array_equal(h.indices, h0.indices)
            and np.array_equal(h.data, h0.data)
        )

    def solve(
        self, hessian: sp.csr_matrix, rhs: np.ndarray, rtol: float = 1e-12
    ) -> np.ndarray:
        """Solve with the pinned vertex's value 0; ``rtol`` bounds the relative residual."""
        h = hessian[self.free][:, self.free].tocsc()
        h.sort_indices()
        b = rhs[self.free]
        x = None
        if self._is_first(h):
            x = self.first[1].solve(b)
        elif self.lu is not None:
            x = self._pcg(h, b, rtol)
        if x is None:
            self._factor(h)
            x = self.lu.solve(b)
        out = np.zeros_like(rhs)
        out[self.free] = x
        return out

    def _pcg(self, h: sp.csc_matrix, b: np.ndarray, rtol: float) -> np.ndarray | None:
        """Conjugate gradients preconditioned by the last factorisation (scipy's ``cg``); None if it does not
        reach ``rtol`` within ``max_pcg`` iterations (then the caller factors afresh)."""
        if np.linalg.norm(b) == 0:
            return self.lu.solve(b)
        preconditioner = spla.LinearOperator(h.shape, matvec=self.lu.solve, dtype=np.float64)

        def count(_x) -> None:
            self.pcg_iterations += 1

        x, info = spla.cg(h, b, x0=self.lu.solve(b), rtol=rtol, maxiter=self.max_pcg, M=preconditioner, callback=count)
        return x if info == 0 else None


def _checked_targets(tri: IntrinsicTriangulation, target_angle_sums, pinned_vertex: int) -> np.ndarray:
    """The target angle sums as float64, after the checks a flat metric needs (Gauss-Bonnet, every vertex used)."""
    theta = np.asarray(target_angle_sums, dtype=np.float64)
    n = tri.n_vertices
    if theta.shape != (n,):
        raise FlatteningError(f"target_angle_sums must have one value per vertex ({n}), got shape {theta.shape}")
    gauss_bonnet = theta.sum() - np.pi * len(tri.faces)
    if abs(gauss_bonnet) > 1e-6 * max(1.0, np.pi * len(tri.faces)):
        raise FlatteningError(
            f"the target angle sums miss the Gauss-Bonnet total by {gauss_bonnet:.3g} rad; "
            "a flat metric with these targets does not exist (wrong boundary or topology)"
        )
    if not 0 <= pinned_vertex < n:
        raise FlatteningError(f"pinned_vertex must be in [0, {n}), got {pinned_vertex}")
    used = np.zeros(n, dtype=bool)
    used[tri.faces.ravel()] = True
    if not used.all():
        raise FlatteningError(f"{int((~used).sum())} vertices belong to no face")
    return theta


def _delaunay_for(faces, base, twin, log_scale):
    """``(faces, base, twin, flips, valid)``: the triangulation Delaunay in the metric ``log_scale`` gives.

    The energy of the Delaunay triangulation of the trial metric (GSC 2021): Ptolemy flips keep
    the conformal class, make every interior triangle valid, and keep the Hessian's weights
    non-negative. Boundary sides cannot be flipped, so a metric that breaks a triangle along the
    boundary is not valid (the caller shortens its step). The inputs are copied only when a flip
    is needed.
    """
    if non_delaunay_edges(faces, base, twin, log_scale=log_scale)[0].size == 0:
        t_faces, t_base, t_twin = faces, base, twin  # nothing to flip: no copies
    else:
        t_faces, t_base, t_twin = faces.copy(), base.copy(), twin.copy()
    try:
        t_flips = flip_to_delaunay(t_faces, t_base, t_twin, log_scale=log_scale, max_rounds=200)
    except FlatteningError:
        return t_faces, t_base, t_twin, 0, False  # rounding-level cycling in an extreme trial metric
    _, t_deg = corner_angles(scaled_lengths(t_faces, t_base, log_scale))
    valid = not np.any(t_deg & np.any(t_twin.reshape(-1, 3) < 0, axis=1))
    return t_faces, t_base, t_twin, t_flips, valid


def ricci_flow(
    tri: IntrinsicTriangulation,
    target_angle_sums: np.ndarray,
    *,
    pinned_vertex: int = 0,
    tol_rad: float = 1e-8,
    max_iterations: int = 100,
    solver: LaplacianSolver | None = None,
    flip: bool = True,
) -> RicciFlowResult:
    """Find the conformal factors whose metric has the target angle sums.

    Parameters
    ----------
    tri : IntrinsicTriangulation
        Ideally intrinsic Delaunay (:func:`latticecad.flattening.intrinsic_delaunay`).
    target_angle_sums : (n,) float
        Θ per vertex, e.g. :func:`cylinder_targets`. Must sum to π times the face count.
    pinned_vertex : int
        The vertex whose conformal factor stays 0.
    tol_rad : float
        Stop when max |Θ_i - Σ θ_i| is below this.
    max_iterations : int
        Newton steps before giving up.
    solver : LaplacianSolver, optional
        Pass one (pinned at ``pinned_vertex``) to reuse its factorization afterwards.
    flip : bool
        Keep the triangulation Delaunay in the evolving metric by Ptolemy flips (the
        conformal class is unchanged). Without flips, a metric that needs them ends
        with degenerate triangles, and the flow raises FlatteningError.

    Raises
    ------
    FlatteningError
        Targets that violate Gauss-Bonnet, a flow that does not converge, or a
        solution with degenerate triangles (the metric needs different
        combinatorics); the message says which and by how much.
    """
    theta = _checked_targets(tri, target_angle_sums, pinned_vertex)
    n = tri.n_vertices
    # The triangulation evolves by Ptolemy flips; start from the (Delaunay) input.
    faces, base, twin = tri.faces.copy(), tri.lengths.copy(), tri.twin.copy()
    log_len0 = np.log(base)
    u = np.zeros(n)
    lengths = base
    grad, degenerate = _gradient(faces, lengths, theta)
    if solver is None:
        solver = LaplacianSolver(n, pinned_vertex)
    elif solver.pinned_vertex != pinned_vertex:
        raise FlatteningError(
            f"the solver pins vertex {solver.pinned_vertex}, the flow pins {pinned_vertex}"
        )
    factorizations_before = solver.factorizations
    history = [float(np.abs(grad).max())]
    energy, energy_noise = _energy(faces, log_len0, u, theta)
    iteration = flips = 0
    while history[-1] > tol_rad:
        if iteration >= max_iterations:
            raise FlatteningError(
                f"the Ricci flow did not reach {tol_rad:g} rad in {max_iterations} Newton steps "
                f"(max angle-sum error {history[-1]:.3g} rad; {int(degenerate.sum())} degenerate triangles)"
            )
        hessian = cotan_laplacian(faces, cotangents(lengths, degenerate), n)
        # Inexact Newton: the step needs about as many digits as the gradient has lost.
        step = solver.solve(
            hessian, -grad, rtol=float(np.clip(history[-1], 1e-12, 1e-3))
        )
        slope = float(grad @ step)
        if not np.isfinite(slope) or slope >= 0:
            raise FlatteningError(
                f"the Newton step is not a descent direction at step {iteration} (slope {slope:.3g}); "
                "the Hessian is singular: the mesh may be disconnected"
            )
        t = min(1.0, MAX_STEP / max(float(np.abs(step).max()), 1e-300))
        while True:
            trial = u + t * step
            if flip:
                t_faces, t_base, t_twin, t_flips, valid = _delaunay_for(faces, base, twin, trial)
            else:
                t_faces, t_base, t_twin, t_flips, valid = faces, base, twin, 0, True
            if valid:
                t_log_len0 = np.log(t_base) if t_flips else log_len0
                trial_energy, trial_noise = _energy(t_faces, t_log_len0, trial, theta)
                if trial_energy <= energy + 1e-4 * t * slope + energy_noise:
                    break
            t *= 0.5
            if t < 1e-10:
                raise FlatteningError(
                    f"the line search stalled at Newton step {iteration} "
                    f"(max angle-sum error {history[-1]:.3g} rad)"
                    + (
                        ""
                        if valid
                        else "; every shorter step breaks a triangle along the boundary"
                    )
                )
        u, energy, energy_noise = trial, trial_energy, trial_noise
        faces, base, twin, log_len0 = t_faces, t_base, t_twin, t_log_len0
        flips += t_flips
        lengths = scaled_lengths(faces, base, u)
        grad, degenerate = _gradient(faces, lengths, theta)
        history.append(float(np.abs(grad).max()))
        iteration += 1
        if not np.isfinite(history[-1]):
            raise FlatteningError(
                f"the Ricci flow produced non-finite angles at step {iteration}"
            )
    if degenerate.any():
        raise FlatteningError(
            f"the flat metric has {int(degenerate.sum())} degenerate triangles on this triangulation; "
            "it cannot be realised without flips (run with flip=True)"
        )
    angles, _ = corner_angles(lengths)
    return RicciFlowResult(
        log_scale=u,
        lengths=lengths,
        iterations=iteration,
        max_angle_error_rad=history[-1],
        history_rad=tuple(history),
        min_angle_rad=float(angles.min()),
        factorizations=solver.factorizations - factorizations_before,
        faces=faces,
        twin=twin,
        flips=flips,
    )
