"""The centre line of the colon (the first piece of the flattening stage)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from latticecad.flattening import CentreLineError, extract_centreline
from latticecad.rendering import Volume
from latticecad.segmentation import segment_colon
from latticecad.synthetic_phantoms import make_phantom


@pytest.fixture(scope="module")
def segmented():
    phantom = make_phantom(seed=3, preset="tiny")
    return phantom, segment_colon(phantom.volume, surfaces=False)


def test_centreline_follows_the_true_centre_line(segmented):
    phantom, result = segmented
    line = extract_centreline(phantom.volume, result.labels, 1, step_mm=1.0)
    np.testing.assert_allclose(np.diff(line.arc_mm), 1.0, rtol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(line.tangents, axis=1), 1.0)
    # Consecutive samples are about one step apart in space too (the spline is resampled by arc).
    np.testing.assert_allclose(np.linalg.norm(np.diff(line.points_lps_mm, axis=0), axis=1), 1.0, rtol=0.02)
    assert line.points_lps_mm[0, 2] <= line.points_lps_mm[-1, 2]  # from the inferior end
    idx = np.rint(phantom.volume.lps_to_index(line.points_lps_mm)).astype(int)
    assert np.mean(result.labels[idx[:, 0], idx[:, 1], idx[:, 2]] == 1) > 0.98
    distance, _ = cKDTree(phantom.truth.centreline_lps_mm).query(line.points_lps_mm)
    assert distance.mean() < 3.0
    assert abs(line.length_mm - phantom.truth.colon_length_mm) < 0.1 * phantom.truth.colon_length_mm
    assert np.all(np.diff(line.spline_parameter) > 0)


def test_each_segment_of_a_collapsed_colon_has_its_centre_line():
    phantom = make_phantom(seed=2, preset="tiny", collapsed=True)
    result = segment_colon(phantom.volume, surfaces=False)
    lengths = [extract_centreline(phantom.volume, result.labels, s.label).length_mm for s in result.lumen.segments]
    assert len(lengths) == 2 and min(lengths) > 30
    assert sum(lengths) < 1.1 * phantom.truth.colon_length_mm


def test_centreline_errors_name_the_problem(segmented):
    phantom, result = segmented
    with pytest.raises(CentreLineError, match="empty"):
        extract_centreline(phantom.volume, result.labels, 7)
    with pytest.raises(CentreLineError, match="do not match"):
        extract_centreline(Volume(np.zeros((4, 4, 4), np.int16), (1, 1, 1)), result.labels, 1)
    with pytest.raises(CentreLineError, match="step_mm"):
        extract_centreline(phantom.volume, result.labels, 1, step_mm=0)
