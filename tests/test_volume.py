import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from latticecad.rendering import Volume
from latticecad.rendering.errors import VolumeError


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 2] *= -1
    return q


def test_identity_geometry_maps_voxel_to_origin_plus_spacing():
    v = Volume(np.zeros((4, 5, 6), np.int16), (2.0, 0.5, 0.7), (10.0, -20.0, 30.0))
    # data[k, j, i] with k=3, j=2, i=1 lies at x = 10 + 1*0.7, y = -20 + 2*0.5, z = 30 + 3*2
    np.testing.assert_allclose(v.index_to_lps([3, 2, 1]), [10.7, -19.0, 36.0])
    np.testing.assert_allclose(v.lps_to_index([10.7, -19.0, 36.0]), [3, 2, 1], atol=1e-12)
    assert v.extent_mm == (6.0, 2.0, 3.5)


@settings(max_examples=50, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    spacing=st.tuples(*[st.floats(0.05, 10.0)] * 3),
    origin=st.tuples(*[st.floats(-1000, 1000)] * 3),
)
def test_index_lps_round_trip_both_ways(seed, spacing, origin):
    rng = np.random.default_rng(seed)
    v = Volume(np.zeros((2, 3, 4), np.float32), spacing, origin, _rotation(rng))
    idx = rng.uniform(-10, 50, (20, 3))
    np.testing.assert_allclose(v.lps_to_index(v.index_to_lps(idx)), idx, atol=1e-8)
    pts = rng.uniform(-500, 500, (20, 3))
    np.testing.assert_allclose(v.index_to_lps(v.lps_to_index(pts)), pts, atol=1e-8)
    # Distances in index space scaled by spacing equal distances in patient space.
    a, b = v.index_to_lps(idx[0]), v.index_to_lps(idx[1])
    d_idx = (idx[0] - idx[1]) * np.array(spacing)
    assert np.isclose(np.linalg.norm(a - b), np.linalg.norm(d_idx), rtol=1e-9)


@pytest.mark.parametrize(
    "spacing, match",
    [((1.0, 0.0, 1.0), "positive"), ((1.0, -1.0, 1.0), "positive"), ((np.nan, 1.0, 1.0), "finite"),
     ((np.inf, 1.0, 1.0), "finite"), ((1.0, 1.0), "3 components")],
)
def test_bad_spacing_is_rejected(spacing, match):
    with pytest.raises(VolumeError, match=match):
        Volume(np.zeros((2, 2, 2)), spacing)


def test_non_orthonormal_direction_is_rejected():
    d = np.eye(3)
    d[0, 1] = 0.1
    with pytest.raises(VolumeError, match="orthonormal"):
        Volume(np.zeros((2, 2, 2)), (1, 1, 1), direction=d)
    with pytest.raises(VolumeError, match="orthonormal"):
        Volume(np.zeros((2, 2, 2)), (1, 1, 1), direction=2 * np.eye(3))


@pytest.mark.parametrize("data", [np.zeros((2, 2)), np.zeros((2, 2, 2, 2)), np.array([[["a"]]]), [[[1]]]])
def test_bad_arrays_are_rejected(data):
    with pytest.raises(VolumeError):
        Volume(data, (1, 1, 1))


def test_direction_is_read_only_and_data_not_copied():
    arr = np.zeros((2, 2, 2), np.int16)
    v = Volume(arr, (1, 1, 1))
    assert v.data is arr
    with pytest.raises(ValueError):
        v.direction[0, 0] = 5
    with pytest.raises(VolumeError, match="shape"):
        v.with_data(np.zeros((3, 2, 2)))
