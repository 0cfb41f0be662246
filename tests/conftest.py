"""Shared fixtures: a tiny phantom, its study folder, and the real scans in ../shared/data."""

from __future__ import annotations

from pathlib import Path

import pytest

from latticecad.pipeline import write_dicom_series
from latticecad.synthetic_phantoms import make_phantom, write_phantom_study

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_data(relative: str) -> Path:
    """Path of a real scan under ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"real data {relative} not found under {SHARED_DATA} (it lives outside the repository)")
    return path


@pytest.fixture(scope="session")
def tiny_phantom():
    return make_phantom(seed=3, preset="tiny")


@pytest.fixture(scope="session")
def tiny_study(tiny_phantom, tmp_path_factory) -> Path:
    """A written tiny phantom study folder (dicom/, truth.json, truth_masks.npz). Do not modify."""
    out = tmp_path_factory.mktemp("study") / "phantom"
    return write_phantom_study(tiny_phantom, out, write_dicom_series)
