"""Segmentation on phantoms (truth known) and on real scans (must not crash)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from conftest import shared_data
from latticecad.pipeline import load_volume
from latticecad.rendering import Volume
from latticecad.segmentation import NoColonFoundError, SegmentationError, clean_topology, find_colon_lumen, segment_colon
from latticecad.segmentation._cleansing import CLASS_AIR, CLASS_AIR_TAGGED, CLASS_AIR_TISSUE, CLASS_TAGGED, CLASS_TISSUE_TAGGED
from latticecad.segmentation._lumen import GAS, TAGGED
from latticecad.segmentation._topology import euler_characteristic, is_simple_configuration
from latticecad.segmentation._surface import mesh_topology
from latticecad.synthetic_phantoms import make_phantom


@pytest.fixture(scope="module")
def default_run():
    phantom = make_phantom(seed=3, preset="tiny")
    return phantom, segment_colon(phantom.volume)


@pytest.fixture(scope="module")
def handles_run():
    phantom = make_phantom(seed=2, preset="tiny", handles=2)
    return phantom, segment_colon(phantom.volume)


@pytest.fixture(scope="module")
def collapsed_run():
    phantom = make_phantom(seed=2, preset="tiny", collapsed=True)
    return phantom, segment_colon(phantom.volume)


@pytest.fixture(scope="module")
def standard_run():
    phantom = make_phantom(seed=3, preset="standard")
    return phantom, segment_colon(phantom.volume)


RUNS = ["default_run", "handles_run", "collapsed_run"]


def _dice(a: np.ndarray, b: np.ndarray) -> float:
    return 2 * np.count_nonzero(a & b) / (np.count_nonzero(a) + np.count_nonzero(b))


@pytest.mark.parametrize("run", RUNS)
def test_lumen_matches_the_truth(run, request):
    phantom, result = request.getfixturevalue(run)
    masks = phantom.truth.masks
    stool = masks.mimic_labels > 0  # the truth lumen includes stool; segmentation rightly does not
    assert _dice(masks.lumen & ~stool, result.cleansing.lumen & ~stool) > 0.98
    assert len(result.lumen.segments) == phantom.truth.expected_lumen_components
    reasons = " ".join(d.reason for d in result.lumen.dropped)
    assert "lung" in reasons  # the lung bases are gas in the body, and not colon


def test_intensity_model_is_estimated_from_the_study():
    for seed in (3, 5):  # different tagging concentrations
        phantom = make_phantom(seed=seed, preset="tiny")
        model = find_colon_lumen(phantom.volume).model
        truth_tagged = phantom.truth.fluid_pools[0].tagged_hu
        assert model.tagged_hu == pytest.approx(truth_tagged, rel=0.1)
        assert -1024 <= model.gas_hu < -950 and 0 < model.tissue_hu < 80
        assert model.gas_hu < model.gas_threshold_hu < model.tissue_hu < model.tagged_threshold_hu < model.tagged_hu


def test_no_tagging_means_no_tagged_model():
    phantom = make_phantom(seed=4, preset="tiny", fluid=False, n_mimics=0)
    result = find_colon_lumen(phantom.volume)
    assert not result.model.has_tagging and not (result.materials == TAGGED).any()
    assert (result.materials == GAS).sum() > 0


def test_a_submerged_polyp_stays_soft_tissue_through_the_noise(standard_run):
    """Noise lifts half a polyp's voxels above the tissue mean; under fluid they are no tissue/tagged
    mixture. Read as one, 40-60 % of a submerged polyp's core went to fat-like values and the biopsy
    image lost the polyp."""
    phantom, result = standard_run
    tissue = result.lumen.model.tissue_hu
    cleansed = result.cleansing.volume.data
    submerged = [p for p in phantom.truth.polyps if p.submerged]
    assert submerged
    for polyp in submerged:
        core = ndimage.binary_erosion(phantom.truth.masks.polyp_labels == polyp.id, iterations=1)
        assert np.mean(cleansed[core] < tissue - 40.0) < 0.05, f"polyp {polyp.id}"


@pytest.mark.parametrize("run", RUNS)
def test_cleansing_removes_tagged_material_and_keeps_polyps(run, request):
    phantom, result = request.getfixturevalue(run)
    masks = phantom.truth.masks
    cleansed = result.cleansing.volume
    assert cleansed.data.dtype == np.int16 and cleansed.spacing_mm == phantom.volume.spacing_mm
    threshold = result.lumen.model.tagged_threshold_hu
    near_lumen = ndimage.binary_dilation(masks.lumen, iterations=2) & (masks.mimic_labels == 0)
    residual_ml = np.count_nonzero(near_lumen & (cleansed.data > threshold)) * np.prod(cleansed.spacing_mm) / 1000
    assert residual_ml < 0.1
    truth_tagged_ml = np.count_nonzero(masks.tagged_fluid) * np.prod(cleansed.spacing_mm) / 1000
    assert result.cleansing.tagged_removed_ml > 0.8 * truth_tagged_ml
    t = result.cleansing.tissue_fraction
    assert t.dtype == np.float32 and t.min() >= 0 and t.max() <= 1
    for polyp in phantom.truth.polyps:
        inside = masks.polyp_labels == polyp.id
        assert np.mean(t[inside] > 0.5) > 0.95, f"polyp {polyp.id} (submerged={polyp.submerged}) lost in cleansing"
    # All five partial-volume classes appear, and each agrees with the tissue fraction.
    classes = result.cleansing.classes
    for code in (CLASS_AIR, CLASS_TAGGED, CLASS_AIR_TISSUE, CLASS_AIR_TAGGED, CLASS_TISSUE_TAGGED):
        assert (classes == code).any(), code
    assert np.all(t[classes == CLASS_AIR] <= 0.5) and np.all(t[classes == CLASS_TAGGED] == 0)
    assert np.median(t[classes == CLASS_AIR]) < 0.05  # gas is gas; the rim holds the mixtures
    mixed = (classes == CLASS_AIR_TISSUE) | (classes == CLASS_TISSUE_TAGGED)
    assert np.all((t[mixed] > 0) & (t[mixed] < 1))
    cube = np.ones((3, 3, 3), dtype=bool)
    rim = ndimage.binary_dilation(result.cleansing.lumen, cube) & ~ndimage.binary_erosion(result.cleansing.lumen, cube)
    assert np.all(rim[mixed])


def _tube_with_fluid_and_junction_polyp(seed: int = 0):
    """A tube of gas over tagged fluid, with a polyp on the wall at the fluid level (a T-junction)."""
    shape = (48, 64, 96)  # (z, y, x), 1 mm voxels; the tube runs along x
    z, y, x = np.indices(shape).astype(float)
    hu = np.full(shape, -1000.0)
    body = ((z - 24) ** 2 / 22**2 + (y - 32) ** 2 / 30**2) < 1
    hu[body] = 40.0
    rho = np.hypot(z - 24, y - 32)
    lumen = (rho < 10) & (x > 8) & (x < 88)
    level_y = 34.0  # fluid where y > level (posterior, supine)
    polyp = ((x - 48) ** 2 + (y - level_y) ** 2 + (z - 14.5) ** 2 < 4.0**2) & lumen  # on the wall at z = 14
    lumen &= ~polyp
    hu[lumen] = -1000.0
    hu[lumen & (y > level_y)] = 600.0
    hu = ndimage.gaussian_filter(hu, 0.6)
    hu += np.random.default_rng(seed).normal(0, 12, shape)
    return Volume(np.clip(hu, -1024, 3071).astype(np.int16), (1.0, 1.0, 1.0)), lumen, polyp, body


def test_t_junction_keeps_the_polyp_and_the_wall():
    volume, lumen, polyp, body = _tube_with_fluid_and_junction_polyp()
    result = segment_colon(volume, surfaces=False)
    t = result.cleansing.tissue_fraction
    assert np.mean(t[polyp] > 0.5) > 0.9
    assert _dice(lumen, result.cleansing.lumen) > 0.97
    # The wall where gas, fluid and tissue meet: no groove along the fluid line.
    wall = ndimage.binary_dilation(lumen | polyp, iterations=2) & ~lumen & body
    z, y, x = np.indices(lumen.shape)
    junction = wall & (np.abs(y - 34) <= 2)
    assert np.mean(t[junction] > 0.5) > 0.9


def test_simple_point_configurations():
    assert not is_simple_configuration(0)  # an isolated voxel
    assert is_simple_configuration(1 << 12)  # one neighbour
    # Two opposite face neighbours only: adding the centre joins two components.
    offsets = [(dz, dy, dx) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dz, dy, dx) != (0, 0, 0)]
    left, right = offsets.index((0, 0, -1)), offsets.index((0, 0, 1))
    assert not is_simple_configuration((1 << left) | (1 << right))
    # A full ring in the z = 0 plane: adding the centre would close a tunnel.
    ring = [offsets.index((0, dy, dx)) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
    assert not is_simple_configuration(sum(1 << i for i in ring))
    # All 26 neighbours: filling the hole closes a cavity.
    assert not is_simple_configuration((1 << 26) - 1)


def test_euler_characteristic_of_basic_solids():
    g = np.indices((20, 20, 20)) - 10
    r = np.sqrt((g**2).sum(0))
    ball = r < 6
    assert euler_characteristic(ball) == 1
    assert euler_characteristic(ball & (r > 3)) == 2  # one cavity
    rho = np.hypot(g[1], g[2])
    torus = (np.hypot(rho - 6, g[0]) < 2.5)
    assert euler_characteristic(torus) == 0


def test_topology_cleanup_makes_each_segment_a_ball(handles_run):
    phantom, result = handles_run
    reports = result.topology
    assert reports[0].euler_before < 1  # the fenestrated folds are handles
    for rep in reports:
        assert rep.euler_after == 1
        seg = result.labels == rep.label
        assert euler_characteristic(seg) == 1
    changed = np.count_nonzero((result.labels > 0) != (result.lumen.labels > 0))
    assert changed < 0.005 * np.count_nonzero(result.labels)  # the least change: a thin cut per handle


def test_topology_cleanup_of_a_torus_cuts_it_once():
    g = np.indices((24, 24, 24)) - 12
    rho = np.hypot(g[1], g[2])
    torus = (np.hypot(rho - 7, g[0]) < 3).astype(np.int32)
    cleaned, (rep,) = clean_topology(torus)
    assert rep.euler_before == 0 and rep.euler_after == 1
    assert 0 < rep.handle_cut_voxels < 40  # one thin cross-section, not half the ring
    hollow = ((np.sqrt((g**2).sum(0)) < 8) & (np.sqrt((g**2).sum(0)) > 3)).astype(np.int32)
    _, (rep,) = clean_topology(hollow)
    assert rep.cavities_filled_voxels > 0 and rep.euler_after == 1


def _true_wall_points(phantom) -> np.ndarray:
    verts, _, _, _ = marching_cubes(np.pad(phantom.truth.masks.lumen.astype(np.float32), 1), 0.5)
    return phantom.volume.index_to_lps(verts - 1)


@pytest.mark.parametrize("run", RUNS + ["standard_run"])
def test_wall_surfaces_are_cylinders_on_the_true_wall(run, request):
    phantom, result = request.getfixturevalue(run)
    assert len(result.surfaces) == len(result.lumen.segments)
    assert result.surface_errors == ()
    truth = cKDTree(_true_wall_points(phantom))
    for surface in result.surfaces:
        topo = mesh_topology(surface.vertices_lps_mm, surface.faces)
        assert topo == {"components": 1, "euler": 0, "boundary_loops": 2, "genus": 0,
                        "edge_manifold": True, "vertex_manifold": True}
        assert len(surface.boundary_loops) == 2
        # Faces are counter-clockwise seen from the lumen: a step along each normal enters it.
        v, f = surface.vertices_lps_mm, surface.faces
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        normal = np.cross(b - a, c - a)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        step = np.rint(phantom.volume.lps_to_index((a + b + c) / 3 + 0.8 * normal)).astype(int)
        assert np.mean(result.labels[step[:, 0], step[:, 1], step[:, 2]] == surface.label) > 0.95
        assert surface.end_points_lps_mm[0][2] <= surface.end_points_lps_mm[1][2]  # rectal (inferior) end first
        d, _ = truth.query(surface.vertices_lps_mm)
        stool = phantom.truth.masks.mimic_labels > 0
        # Vertices on untagged stool are real tissue surfaces the truth wall lacks: leave them out.
        idx = np.clip(np.rint(phantom.volume.lps_to_index(surface.vertices_lps_mm)).astype(int), 0,
                      np.array(phantom.volume.shape) - 1)
        near_stool = ndimage.binary_dilation(stool, iterations=3)[idx[:, 0], idx[:, 1], idx[:, 2]]
        d = d[~near_stool]
        assert d.mean() < 0.6 and np.quantile(d, 0.95) < 1.5


@pytest.mark.parametrize("run", ["default_run", "standard_run"])
def test_every_polyp_is_on_the_surface_with_its_height(run, request):
    phantom, result = request.getfixturevalue(run)
    vertices = np.concatenate([s.vertices_lps_mm for s in result.surfaces])
    tree = cKDTree(vertices)
    for polyp in phantom.truth.polyps:
        d, _ = tree.query(polyp.tip_lps_mm)
        assert d < 1.0, f"polyp {polyp.id} tip is {d:.2f} mm from the surface (submerged={polyp.submerged})"


# -- bad input ---------------------------------------------------------------------


def test_constant_nan_and_tiny_volumes_are_refused():
    with pytest.raises(SegmentationError, match="constant"):
        segment_colon(Volume(np.full((20, 20, 20), 40, np.int16), (1, 1, 1)))
    data = np.zeros((20, 20, 20), np.float32)
    data[3, 4, 5] = np.nan
    with pytest.raises(SegmentationError, match="NaN"):
        segment_colon(Volume(data, (1, 1, 1)))
    with pytest.raises(SegmentationError, match="too small"):
        segment_colon(Volume(np.zeros((2, 20, 20), np.int16), (1, 1, 1)))
    with pytest.raises(NoColonFoundError, match="no distended colon|no gas"):
        body = np.full((30, 40, 40), -1000, np.int16)
        body[:, 5:35, 5:35] = 40
        segment_colon(Volume(body, (1, 1, 1)))


def test_head_ct_in_hu_gets_no_candidates(tmp_path):
    from latticecad.pipeline import NOT_CTC, run_study
    from latticecad.pipeline._artefacts import write_nifti

    head = load_volume(shared_data("headsq/headsq.mhd"))
    # headsq is unsigned (0 = air, ~1000 = soft tissue): shift it to HU. Its airways are gas tubes
    # (the segmentation judges anatomy, not where gas lies), so the applicability check refuses it.
    hu = Volume(head.data.astype(np.int16) - 1024, head.spacing_mm, head.origin_lps_mm, head.direction)
    write_nifti(hu, tmp_path / "head.nii.gz")
    result = run_study(tmp_path / "head.nii.gz", tmp_path / "out")
    assert result.status == NOT_CTC and result.candidates == [] and "the scan covers 138 mm" in result.reason


def test_real_abdomen_without_insufflation_does_not_crash():
    volume = load_volume(shared_data("totalsegmentator_example/example_ct.nii.gz"))
    try:
        result = segment_colon(volume)
    except NoColonFoundError as exc:
        assert "no distended colon" in str(exc) or "no gas" in str(exc)
    else:
        assert all(s.volume_ml >= 5.0 for s in result.lumen.segments)
        # Every segment has a cylinder, or a stated reason why not.
        assert len(result.surfaces) + len(result.surface_errors) == len(result.lumen.segments)
        assert all("segment" in message for _, message in result.surface_errors)


def test_a_tissue_bridge_across_the_lumen_is_removed_not_cut_around():
    """Touching folds: a thin tissue rod across a tube is a handle; removing the rod is the least change."""
    z, y, x = np.indices((30, 30, 60))
    tube = (np.hypot(z - 15, y - 15) < 9) & (x > 3) & (x < 56)
    rod = (np.hypot(z - 15, x - 30) <= 1.0) & tube  # along y, through the middle of the lumen
    lumen = (tube & ~rod).astype(np.int32)
    assert euler_characteristic(lumen > 0) == 0  # the rod makes a handle
    cleaned, (rep,) = clean_topology(lumen)
    assert rep.euler_after == 1 and euler_characteristic(cleaned > 0) == 1
    assert rep.handle_cut_voxels == 0 and 0 < rep.bridge_removed_voxels <= rod.sum()
    assert np.all(cleaned[tube & ~rod] == 1)  # nothing of the lumen was cut away


def test_a_submerged_polyp_keeps_its_tissue_values_at_low_dose():
    """60 HU of noise: read voxel by voxel, a third of a submerged 10 mm polyp's core became
    tissue/tagged mixture (fat-like, or gas) and the biopsy image lost it. Read on 3x3x3 medians,
    the core keeps its values (noise and all, as under gas) and the fluid still goes."""
    from latticecad.segmentation import cleanse
    from latticecad.segmentation._intensity import IntensityModel
    from latticecad.segmentation._lumen import GAS, TAGGED, LumenResult

    rng = np.random.default_rng(3)
    shape = (40, 56, 48)
    z, y, x = np.indices(shape)
    hu = np.full(shape, 30.0, dtype=np.float32)  # the wall
    lumen = (y >= 8) & (y < 48) & (x >= 6) & (x < 42) & (z >= 4) & (z < 36)
    fluid = lumen & (y >= 30)  # y is down: the pool below the gas
    polyp = (z - 20) ** 2 + (y - 44) ** 2 + (x - 24) ** 2 <= 7**2  # on the floor, under the fluid
    hu[lumen] = -1000.0
    hu[fluid] = 400.0
    hu[polyp] = 55.0
    hu = ndimage.gaussian_filter(hu, 0.7)  # the scanner's blur
    hu += ndimage.gaussian_filter(rng.normal(0.0, 90.0, shape), 0.5).astype(np.float32)  # ~60 HU, correlated
    materials = np.zeros(shape, dtype=np.uint8)
    materials[lumen & ~fluid & (hu < -500)] = GAS
    materials[(ndimage.binary_dilation(lumen, iterations=1) & (hu > 215)) & ~polyp] = TAGGED
    labels = ((materials == GAS) | (materials == TAGGED)).astype(np.int32)
    model = IntensityModel(gas_hu=-1000.0, tissue_hu=15.0, tagged_hu=400.0, gas_threshold_hu=-500.0,
                           tagged_threshold_hu=215.0, noise_sd_hu=float(np.std(hu[:, 50:, :][:, 2:, :])))  # fmt: skip
    result = cleanse(Volume(hu.astype(np.int16), (0.7, 0.7, 0.7)), LumenResult(
        labels, materials, np.ones(shape, dtype=bool), model, (1, 1), ()))  # fmt: skip
    core = ndimage.binary_erosion(polyp, iterations=2)
    cleansed = result.volume.data.astype(np.float64)
    assert abs(cleansed[core].mean() - hu[core].mean()) < 10.0
    assert np.mean(cleansed[core] < model.tissue_hu - 100.0) < np.mean(hu[core] < model.tissue_hu - 100.0) + 0.03
    assert np.mean(result.tissue_fraction[polyp] > 0.5) > 0.9
    pool = ndimage.binary_erosion(materials == TAGGED, iterations=1)
    assert np.all(cleansed[pool] < -900)
