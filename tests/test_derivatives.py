"""Gaussian derivatives at points: the kernels, the float64 definition, and the OpenCL kernel against it."""

from __future__ import annotations

import numpy as np
import pytest
from latticecad.rendering import LatticeCADError
from latticecad.rendering._derivatives import (
    DERIVATIVE_ORDERS,
    gaussian_derivative_kernels,
    gaussian_derivatives_at_points,
    gaussian_derivatives_at_points_reference,
)
from scipy.ndimage import correlate1d, map_coordinates


def _filter_then_interpolate(data, points, sigma):
    """The definition spelled out with scipy: filter the whole volume, then interpolate trilinearly."""
    kernels = [gaussian_derivative_kernels(float(s)) for s in sigma]
    columns = []
    for order in DERIVATIVE_ORDERS:
        field = np.asarray(data, dtype=np.float64)
        for axis in range(3):
            field = correlate1d(field, kernels[axis][order[axis]], axis=axis, mode="reflect")
        columns.append(map_coordinates(field, points.T, order=1, mode="nearest"))
    return np.column_stack(columns)


def _points(shape, n, seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.5, np.array(shape) - 0.5, size=(n, 3))
    # The grid's corners and faces, exactly on a voxel, and half a voxel outside.
    pts[:4] = [[-0.5, -0.5, -0.5], np.array(shape) - 0.5, [0, 0, 0], np.array(shape) - 1.0]
    return pts


def test_kernels_are_exact_on_polynomials_at_every_scale():
    for sigma in (1e-300, 0.01, 0.1, 0.3, 0.6, 1.0, 2.3, 4.0, 20.0):
        k0, k1, k2 = gaussian_derivative_kernels(sigma)
        x = np.arange(len(k0)) - len(k0) // 2
        assert np.all(np.isfinite(np.concatenate([k0, k1, k2]))), sigma
        assert k0.sum() == pytest.approx(1, abs=1e-14) and np.sum(x * k1) == pytest.approx(1, abs=1e-13)
        assert k1.sum() == pytest.approx(0, abs=1e-14) and k2.sum() == pytest.approx(0, abs=1e-14)
        assert np.sum(x**2 * k2) == pytest.approx(2, abs=1e-12) and np.sum(x * k2) == pytest.approx(0, abs=1e-14)
    # A vanishing Gaussian leaves the central differences, not 0/0.
    k0, k1, k2 = gaussian_derivative_kernels(0.05)
    np.testing.assert_allclose(k1, [-0.5, 0, 0.5], atol=1e-15)
    np.testing.assert_allclose(k2, [1, -2, 1], atol=1e-15)
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(LatticeCADError, match="sigma must be a positive number"):
            gaussian_derivative_kernels(bad)


def test_reference_is_filtering_the_volume_then_interpolating():
    rng = np.random.default_rng(0)
    data = (rng.normal(size=(17, 19, 21)) * 300).astype(np.int16)
    sigma = np.array([1.0, 1.43, 1.43])  # 1.5 mm on 1.5 x 1.05 x 1.05 mm voxels
    pts = _points(data.shape, 200, 1)
    expected = _filter_then_interpolate(data, pts, sigma)
    np.testing.assert_allclose(gaussian_derivatives_at_points_reference(data, pts, sigma), expected,
                               rtol=0, atol=1e-10 * np.abs(expected).max())  # fmt: skip


def test_derivatives_of_a_quadratic_are_exact_inside():
    z, y, x = np.indices((30, 31, 32), dtype=np.float64)
    quad = 3.0 + 0.5 * x - 0.2 * y + 0.1 * z + 0.05 * x * x - 0.03 * y * z + 0.02 * z * z
    sigma = np.array([1.2, 1.7, 2.1])
    pts = np.random.default_rng(2).uniform([12, 12, 12], [18, 19, 20], size=(50, 3))
    pz, py, px = pts.T
    # Interpolating a quadratic's exact derivatives trilinearly: exact on the linear ones, and the
    # constant second derivatives stay constant.
    exact = {(0, 0, 1): 0.5 + 0.1 * px, (0, 0, 2): 0.1, (0, 1, 0): -0.2 - 0.03 * pz, (0, 1, 1): 0.0,
             (0, 2, 0): 0.0, (1, 0, 0): 0.1 - 0.03 * py + 0.04 * pz, (1, 0, 1): 0.0, (1, 1, 0): -0.03,
             (2, 0, 0): 0.04}  # fmt: skip
    reference = gaussian_derivatives_at_points_reference(quad, pts, sigma)
    fast = gaussian_derivatives_at_points(quad, pts, sigma)  # float32 volume and sums
    for j, order in enumerate(DERIVATIVE_ORDERS):
        want = np.broadcast_to(exact[order], (len(pts),))
        np.testing.assert_allclose(reference[:, j], want, atol=1e-9, err_msg=str(order))
        np.testing.assert_allclose(fast[:, j], want, atol=2e-5, err_msg=str(order))


@pytest.mark.parametrize(
    "shape, dtype, sigma",
    [
        ((20, 23, 26), np.int16, (1.5, 2.14, 2.14)),  # CT at 1 x 0.7 x 0.7 mm, sigma 1.5 mm
        ((12, 13, 14), np.uint8, (0.7, 1.0, 1.3)),
        ((12, 13, 14), np.float64, (1.0, 1.0, 1.0)),  # converted to float32
        ((1, 15, 16), np.float32, (1.0, 1.2, 1.2)),  # a single slice: z reflects onto itself
        ((1, 1, 1), np.float32, (1.0, 1.0, 1.0)),  # a single voxel: every derivative is 0
        ((4, 5, 6), np.float32, (3.0, 3.0, 3.0)),  # windows wider than the volume reflect many times
        ((10, 10, 10), np.float32, (0.01, 0.2, 5.0)),  # a vanishing and a wide Gaussian
    ],
)
def test_opencl_kernel_matches_the_reference(shape, dtype, sigma):
    rng = np.random.default_rng(3)
    data = (rng.normal(size=shape) * (40 if dtype == np.uint8 else 500) + (100 if dtype == np.uint8 else 0))
    data = np.clip(data, 0, 255).astype(dtype) if dtype == np.uint8 else data.astype(dtype)
    pts = _points(shape, 300, 4)
    reference = gaussian_derivatives_at_points_reference(data, pts, sigma)
    fast = gaussian_derivatives_at_points(data, pts, sigma)
    scale = max(np.abs(reference).max(), float(np.abs(data).max()))
    np.testing.assert_allclose(fast, reference, rtol=0, atol=1e-5 * scale)
    # What a GPU gets: only the box the windows reach. The same numbers (points near a face included).
    cropped = gaussian_derivatives_at_points(data, pts[4:40], sigma, crop=True)
    np.testing.assert_allclose(cropped, fast[4:40], rtol=0, atol=1e-6 * scale)
    inner = pts[(pts > 3).all(axis=1) & (pts < np.array(shape) - 4).all(axis=1)][:20]
    if len(inner):
        np.testing.assert_allclose(gaussian_derivatives_at_points(data, inner, sigma, crop=True),
                                   gaussian_derivatives_at_points(data, inner, sigma), rtol=0, atol=1e-6 * scale)  # fmt: skip
    if shape == (1, 1, 1):
        assert np.abs(fast).max() <= 1e-6 * float(np.abs(data).max())


def test_close_to_scipys_gaussian_derivatives_on_a_smooth_field():
    """The cut, corrected kernels are a slightly different discretisation of scipy's 4-sigma operator."""
    from scipy.ndimage import gaussian_filter

    field = gaussian_filter(np.random.default_rng(1).normal(size=(40, 41, 42)), 2.0)
    sigma = np.array([1.2, 1.7, 2.1])
    z, y, x = np.mgrid[10:30, 10:31, 10:32]
    pts = np.column_stack([z.ravel(), y.ravel(), x.ravel()]).astype(np.float64)
    ours = gaussian_derivatives_at_points(field.astype(np.float32), pts, sigma)
    for j, order in enumerate(DERIVATIVE_ORDERS):
        scipys = gaussian_filter(field, sigma, order=list(order))[10:30, 10:31, 10:32].ravel()
        assert np.abs(ours[:, j] - scipys).max() < 0.05 * np.abs(scipys).max(), order


def test_constant_volume_has_no_derivatives():
    data = np.full((9, 10, 11), 40, np.int16)
    pts = _points(data.shape, 100, 5)
    assert np.abs(gaussian_derivatives_at_points_reference(data, pts, 1.5)).max() < 1e-12
    assert np.abs(gaussian_derivatives_at_points(data, pts, 1.5)).max() < 1e-4  # float32 kernels' sums


def test_bad_input_is_refused_with_what_was_expected():
    data = np.zeros((5, 5, 5), np.float32)
    assert gaussian_derivatives_at_points(data, np.zeros((0, 3)), 1.0).shape == (0, 9)
    with pytest.raises(LatticeCADError, match="points must be finite"):
        gaussian_derivatives_at_points(data, np.array([[1.0, np.nan, 2.0]]), 1.0)
    with pytest.raises(LatticeCADError, match=r"\(n, 3\)"):
        gaussian_derivatives_at_points(data, np.zeros((4, 2)), 1.0)
    with pytest.raises(LatticeCADError, match="non-empty 3-D"):
        gaussian_derivatives_at_points(np.zeros((5, 5)), np.zeros((1, 3)), 1.0)
    with pytest.raises(LatticeCADError, match="positive numbers"):
        gaussian_derivatives_at_points(data, np.zeros((1, 3)), (1.0, 0.0, 1.0))
    with pytest.raises(LatticeCADError, match="kernel radius above 64"):
        gaussian_derivatives_at_points(data, np.zeros((1, 3)), 30.0)
    with pytest.raises(LatticeCADError, match="backend"):
        gaussian_derivatives_at_points(data, np.zeros((1, 3)), 1.0, backend="cuda")
