"""Synthetic phantoms: determinism, and the truth checked against the image."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from scipy import ndimage
from skimage.measure import euler_number

from latticecad.pipeline import load_dicom_study, write_dicom_series
from latticecad.synthetic_phantoms import PRESETS, load_truth_masks, make_phantom, write_phantom_study


def _folder_digest(folder):
    h = hashlib.sha256()
    for f in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(f.relative_to(folder).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def test_same_seed_gives_the_same_bytes(tmp_path):
    a = make_phantom(seed=11, preset="tiny")
    b = make_phantom(seed=11, preset="tiny")
    assert a.volume.data.tobytes() == b.volume.data.tobytes()
    for name in ("lumen", "tagged_fluid", "polyp_labels", "mimic_labels"):
        assert np.array_equal(getattr(a.truth.masks, name), getattr(b.truth.masks, name))
    write_phantom_study(a, tmp_path / "a", write_dicom_series)
    write_phantom_study(b, tmp_path / "b", write_dicom_series)
    assert _folder_digest(tmp_path / "a") == _folder_digest(tmp_path / "b")
    c = make_phantom(seed=12, preset="tiny")
    assert c.volume.data.tobytes() != a.volume.data.tobytes()


def test_study_folder_geometry_matches_its_truth_file(tiny_study, tiny_phantom):
    truth = json.loads((tiny_study / "truth.json").read_text())
    study = load_dicom_study(tiny_study / "dicom")
    v = study.volume
    assert list(v.shape) == truth["volume"]["shape_zyx"]
    assert list(v.spacing_mm) == truth["volume"]["spacing_mm_zyx"]
    assert list(v.origin_lps_mm) == truth["volume"]["origin_lps_mm"]
    assert v.direction.tolist() == truth["volume"]["direction"]
    assert np.array_equal(v.data, tiny_phantom.volume.data)
    masks = load_truth_masks(tiny_study)
    assert masks.lumen.shape == v.shape and masks.lumen.sum() == tiny_phantom.truth.masks.lumen.sum()
    # Polyp centres in truth.json fall on their own mask voxels' neighbourhood.
    for p in truth["polyps"]:
        k, j, i = np.rint(v.lps_to_index(p["centre_lps_mm"])).astype(int)
        labels = masks.polyp_labels[max(k - 1, 0) : k + 2, max(j - 1, 0) : j + 2, max(i - 1, 0) : i + 2]
        assert (labels == p["id"]).any()


def test_polyps_protrude_into_the_lumen_and_look_like_tissue(tiny_phantom):
    v, t = tiny_phantom.volume, tiny_phantom.truth
    lumen = t.masks.lumen
    types = {p.type for p in t.polyps}
    assert len(t.polyps) == PRESETS["tiny"].n_polyps and len(types) >= 2
    for p in t.polyps:
        mask = t.masks.polyp_labels == p.id
        assert mask.sum() == p.n_voxels > 5
        assert not (mask & lumen).any()
        # Most of the polyp's surface faces the lumen (it sticks out of the wall).
        shell = ndimage.binary_dilation(mask) & ~mask
        assert (shell & lumen).sum() > 0.3 * shell.sum()
        # Tissue density inside (partial volume lowers it at the edge).
        core = ndimage.binary_erosion(mask) if ndimage.binary_erosion(mask).any() else mask
        assert v.data[core].mean() > -150
        # The tip lies the polyp's height from its base, along its normal.
        tip, base, n = map(np.asarray, (p.tip_lps_mm, p.base_lps_mm, p.normal_lps))
        assert np.isclose(np.linalg.norm(n), 1.0)
        assert np.isclose((tip - base) @ n, p.height_mm, atol=1e-3)  # truth rounds to um
        assert p.diameter_mm >= PRESETS["tiny"].polyp_diameter_mm[0] - 1e-9
    assert any(p.submerged for p in t.polyps)


def test_tagged_fluid_lies_below_its_horizontal_level(tiny_phantom):
    v, t = tiny_phantom.volume, tiny_phantom.truth
    fluid = t.masks.tagged_fluid
    assert fluid.sum() > 0 and not (fluid & ~t.masks.lumen).any()
    ys = v.origin_lps_mm[1] + v.spacing_mm[1] * np.arange(v.shape[1])
    y_of_fluid = ys[np.nonzero(fluid)[1]]
    lowest_level = min(q.level_depth_mm for q in t.fluid_pools if q.n_voxels)
    assert y_of_fluid.min() > lowest_level  # no voxel above (anterior of) every level
    assert sum(q.n_voxels for q in t.fluid_pools) >= fluid.sum()
    core = ndimage.binary_erosion(fluid)
    tagged_hu = t.fluid_pools[0].tagged_hu
    assert 300 <= tagged_hu <= 900
    assert abs(np.median(v.data[core]) - tagged_hu) < 0.1 * tagged_hu
    # Submerged polyps sit below the level of their pool.
    for p in t.polyps:
        if p.submerged:
            pool = next(q for q in t.fluid_pools if q.arc_range_mm[0] <= p.arc_length_mm <= q.arc_range_mm[1])
            assert p.tip_lps_mm[1] > pool.level_depth_mm


def test_lumen_is_air_and_the_body_has_other_air(tiny_phantom):
    v, t = tiny_phantom.volume, tiny_phantom.truth
    air_lumen = ndimage.binary_erosion(t.masks.lumen & ~t.masks.tagged_fluid & (t.masks.mimic_labels == 0))
    assert np.median(v.data[air_lumen]) < -900
    # Air in the body that is not the colon (lungs, stomach), in components of its own.
    air = v.data < -600
    outside = ndimage.label(air)[0]
    outside_label = outside[0, 0, 0]
    body_air = air & (outside != outside_label)
    labels, n = ndimage.label(body_air)
    colon_labels = set(np.unique(labels[t.masks.lumen & body_air])) - {0}
    colon_region = ndimage.binary_dilation(t.masks.lumen, iterations=2)
    for lab in colon_labels:
        assert not ((labels == lab) & ~colon_region).any(), "colon air touches other air"
    other = body_air & ~colon_region
    assert other.sum() > 0.2 * air_lumen.sum()


@pytest.mark.parametrize("seed", [2, 3, 4, 5])
def test_lumen_topology_matches_what_was_asked_for(seed):
    plain = make_phantom(seed=seed, preset="tiny")
    assert ndimage.label(plain.truth.masks.lumen)[1] == plain.truth.expected_lumen_components == 1
    assert euler_number(plain.truth.masks.lumen, connectivity=1) == 1  # a solid without handles
    handle = make_phantom(seed=seed, preset="tiny", handles=1)
    assert len(handle.truth.handles) == 1
    assert ndimage.label(handle.truth.masks.lumen)[1] == 1
    assert euler_number(handle.truth.masks.lumen, connectivity=1) == 0  # one handle


def test_collapsed_segment_splits_the_lumen():
    ph = make_phantom(seed=3, preset="tiny", collapsed=True)
    assert ph.truth.expected_lumen_components == 2 and len(ph.truth.collapsed_segments) == 1
    labels, n = ndimage.label(ph.truth.masks.lumen)
    assert n == 2
    a, b = ph.truth.collapsed_segments[0]
    cl = ph.truth.centreline_lps_mm
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(cl, axis=0), axis=1))])
    assert np.all(ph.truth.centreline_radius_mm[(arc > a + 1) & (arc < b - 1)] == 0)


def test_colon_length_is_configurable():
    natural = make_phantom(seed=1, preset="tiny").truth.colon_length_mm
    for target in (0.8 * natural, 1.15 * natural):
        ph = make_phantom(seed=1, preset="tiny", colon_length_mm=target, n_polyps=2, n_mimics=0)
        assert abs(ph.truth.colon_length_mm - target) < 0.01 * target
    with pytest.raises(ValueError, match="too long"):
        make_phantom(seed=1, preset="tiny", colon_length_mm=20 * natural)


def test_bad_options_are_rejected():
    with pytest.raises(ValueError, match="unknown phantom preset"):
        make_phantom(0, "huge")
    with pytest.raises(ValueError, match="seed"):
        make_phantom(-1, "tiny")
    with pytest.raises(TypeError):
        make_phantom(0, "tiny", no_such_option=1)
    with pytest.raises(ValueError, match="polyp_diameter_mm"):
        make_phantom(0, "tiny", polyp_diameter_mm=(5.0, 2.0))


def test_presets_have_the_promised_sizes():
    assert PRESETS["full"].shape_zyx == (460, 512, 512)
    assert PRESETS["full"].spacing_mm == (1.0, 0.7, 0.7)
    assert PRESETS["tiny"].shape_zyx[0] * PRESETS["tiny"].shape_zyx[1] * PRESETS["tiny"].shape_zyx[2] < 2e6


@pytest.mark.slow
@pytest.mark.parametrize(
    "preset",
    [
        "standard",
        pytest.param(
            "full",
            marks=pytest.mark.xfail(
                reason="known defect: the full preset (seed 0) has a second lumen component; see the issue note",
                strict=True,
            ),
        ),
    ],
)
def test_large_presets_generate_with_consistent_truth(preset):
    ph = make_phantom(seed=0, preset=preset)
    t = ph.truth
    assert ph.volume.shape == PRESETS[preset].shape_zyx
    assert len(t.polyps) == PRESETS[preset].n_polyps
    assert ndimage.label(t.masks.lumen)[1] == 1
    d = [p.diameter_mm for p in t.polyps]
    assert min(d) >= 3.0 and max(d) <= 20.0
    for p in t.polyps:
        assert not ((t.masks.polyp_labels == p.id) & t.masks.lumen).any()
