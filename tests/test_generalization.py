"""Generalization (issue 14): the CAD judges anatomy, not where things lie in the field or what one generator draws."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from conftest import shared_data
from latticecad.rendering import Volume
from latticecad.segmentation import find_colon_lumen
from latticecad.segmentation._intensity import body_mask, estimate_gas_and_tissue


# --------------------------------------------------------------------------
# 1. lungs and body by anatomy, not by an edge
# --------------------------------------------------------------------------
def _real_abdomen():
    nib = pytest.importorskip("nibabel")
    from latticecad.pipeline._volume_io import load_volume

    volume = load_volume(shared_data("totalsegmentator_example/example_ct.nii.gz"))
    # TotalSegmentator's labels cover the top 30 slices (example_ct_sm is that slab; its affine is not).
    seg = np.asarray(nib.load(shared_data("totalsegmentator_example/example_seg.nii.gz")).dataobj).transpose(2, 1, 0)
    labels = np.zeros(volume.shape, dtype=np.uint8)
    labels[-30:] = seg
    return volume, labels


def test_real_abdomen_keeps_the_colon_gas_at_the_top_slice_and_drops_lungs_and_outside_air():
    volume, labels = _real_abdomen()
    lumen = find_colon_lumen(volume)
    colon, lungs = labels == 20, np.isin(labels, [10, 11, 12, 13, 14])
    # The transverse colon runs out of the top of the slab: it is kept, and says so.
    biggest = lumen.labels == 1
    assert np.count_nonzero(biggest & colon) > 0.5 * np.count_nonzero(biggest[-30:])
    assert "superior" in lumen.segments[0].cut_at and "superior" in lumen.colon_cut_at
    assert np.count_nonzero(lumen.mask & lungs) == 0
    lung_drops = [d for d in lumen.dropped if d.reason.startswith("lung")]
    assert sum(d.volume_ml for d in lung_drops) > 80  # both lung bases (39 + 67 ml)
    # No segment is air around the patient: every kept segment lies away from the skin.
    body = lumen.body
    depth = ndimage.distance_transform_edt(body, sampling=volume.spacing_mm)
    for seg in lumen.segments:
        assert np.median(depth[lumen.labels == seg.label]) > 15.0, seg


def test_air_between_skin_and_a_blanket_is_outside_the_body():
    z, y, x = np.mgrid[0:20, 0:120, 0:120]
    r = np.hypot(y - 60, x - 60)
    hu = np.full((20, 120, 120), -1000.0, dtype=np.float32)
    hu[r < 40] = 40.0  # the patient
    hu[(r > 46) & (r < 47.2)] = 0.0  # a blanket all round, 1 mm thick, 6 mm off the skin
    hu[(r < 8)] = -1000.0  # gas inside
    body = body_mask(hu, -500.0, spacing_mm=(1.0, 1.0, 1.0))
    assert body[10, 60, 60] and body[10, 60, 25]  # the gas inside and the tissue
    assert not body[10, 60, 60 + 43] and not body[10, 60, 60 - 43]  # the air gap under the blanket
    gap = (r[0] > 41) & (r[0] < 46)
    assert not body[:, gap].any()


def test_padding_values_are_air_outside_the_body_not_a_class_of_their_own():
    rng = np.random.default_rng(0)
    data = np.full((24, 80, 80), -1000, dtype=np.int16)
    yy, xx = np.mgrid[0:80, 0:80]
    data[:, np.hypot(yy - 40, xx - 40) < 30] = 40
    data[:, np.hypot(yy - 40, xx - 40) < 6] = -1000  # gas inside
    data[:, np.hypot(yy - 40, xx - 40) > 38] = -3024  # outside the reconstruction circle
    data = (data + rng.normal(0, 10, data.shape)).astype(np.int16)
    base, body, hu = estimate_gas_and_tissue(Volume(data, (1.0, 1.0, 1.0)))
    assert -1050 < base.gas_hu < -950 and 0 < base.tissue_hu < 80  # padding did not take the gas class
    assert body[12, 40, 40] and not body[12, 2, 2] and not body[12, 40, 75]
    assert hu.min() >= -1024


# --------------------------------------------------------------------------
# 1 and 5. a colon cut by the scan range, on the phantom family
# --------------------------------------------------------------------------
def test_a_colon_cut_at_the_top_of_the_field_is_kept_and_reported():
    from latticecad.synthetic_phantoms import make_phantom, variation_options

    phantom = make_phantom(5, "tiny", **variation_options("tiny", scan_range="cut_top"))
    t = phantom.truth
    assert t.colon_cut_at == ("superior",) and t.masks.lumen[-1].any()  # the lumen reaches the top slice
    lumen = find_colon_lumen(phantom.volume)
    assert lumen.colon_cut_at == ("superior",)
    truth = t.masks.lumen | t.masks.tagged_fluid
    dice = 2 * np.count_nonzero(lumen.mask & truth) / (lumen.mask.sum() + truth.sum())
    assert dice > 0.98
    # The uncut study says nothing is cut.
    assert find_colon_lumen(make_phantom(5, "tiny").volume).colon_cut_at == ()


def test_the_cut_bottom_and_the_polyps_beyond_a_cut_leave_the_truth():
    from latticecad.synthetic_phantoms import make_phantom, variation_options

    full = make_phantom(5, "tiny")
    cut = make_phantom(5, "tiny", **variation_options("tiny", scan_range="cut_bottom"))
    assert cut.truth.colon_cut_at == ("inferior",) and cut.volume.shape[0] < full.volume.shape[0]
    # The cut keeps the superior slices: same values there, same LPS positions.
    k = full.volume.shape[0] - cut.volume.shape[0]
    np.testing.assert_array_equal(cut.volume.data, full.volume.data[k:])
    np.testing.assert_allclose(cut.volume.origin_lps_mm, full.volume.index_to_lps(np.array([k, 0.0, 0.0])))
    ids = np.unique(cut.truth.masks.polyp_labels)
    assert ids[ids > 0].tolist() == [p.id for p in cut.truth.polyps]  # renumbered 1..n, no polyp split


@pytest.mark.parametrize("position, axis, sign", [("supine", 1, 1), ("prone", 1, -1), ("left_decubitus", 0, 1)])
def test_fluid_settles_where_the_position_puts_it(position, axis, sign):
    from latticecad.synthetic_phantoms import make_phantom

    phantom = make_phantom(5, "tiny", position=position)
    m, vol = phantom.truth.masks, phantom.volume
    assert phantom.truth.gravity_lps[axis] == sign
    lps = lambda mask: vol.index_to_lps(np.argwhere(mask).astype(float)).mean(axis=0)  # noqa: E731
    # Tagged fluid lies deeper along gravity than the lumen it fills.
    assert sign * (lps(m.tagged_fluid)[axis] - lps(m.lumen)[axis]) > 2.0
    if position == "prone":  # stored as a prone scan is: rows and columns reversed
        np.testing.assert_array_equal(np.diag(vol.direction), [-1.0, -1.0, 1.0])


def test_the_default_point_of_every_axis_is_todays_phantom():
    from latticecad.synthetic_phantoms import VARIATION_AXES, make_phantom, variation_options

    today = make_phantom(2, "tiny").volume.data
    for axis, points in VARIATION_AXES.items():
        default = next(iter(points))
        assert variation_options("tiny", **{axis: default}) == {}, axis
    np.testing.assert_array_equal(make_phantom(2, "tiny", **variation_options("tiny", habitus="slim")).volume.data, today)


@pytest.mark.parametrize(
    "options, message",
    [
        ({"position": "standing"}, "position must be one of"),
        ({"scan_range": "half"}, "scan_range must be one of"),
        ({"distension": 0.1}, "distension must be in"),
        ({"fat_mm": -3.0}, "fat_mm must be in"),
        ({"flat_share": 2.0}, "flat_share must be in"),
        ({"tagged_hu_range": (0.0, 0.0)}, "for a study without tagging set fluid=False"),
    ],
)
def test_variation_options_out_of_range_are_named(options, message):
    from latticecad.synthetic_phantoms import make_phantom

    with pytest.raises(ValueError, match=message):
        make_phantom(0, "tiny", **options)


def test_unknown_axes_and_points_are_named():
    from latticecad.synthetic_phantoms import variation_options

    with pytest.raises(ValueError, match="unknown variation axis 'weather'"):
        variation_options("tiny", weather="rain")
    with pytest.raises(ValueError, match="unknown point 'huge' of axis habitus"):
        variation_options("tiny", habitus="huge")


def test_habitus_grows_the_field_and_the_fat_not_the_colon():
    from latticecad.synthetic_phantoms import make_phantom

    slim, obese = make_phantom(4, "tiny"), make_phantom(4, "tiny", fat_mm=30.0)
    assert obese.volume.shape[1] > slim.volume.shape[1] and obese.volume.shape[2] > slim.volume.shape[2]
    assert obese.truth.colon_length_mm == slim.truth.colon_length_mm
    assert obese.truth.masks.lumen.sum() == pytest.approx(slim.truth.masks.lumen.sum(), rel=0.02)


# --------------------------------------------------------------------------
# 4. size as radiologists measure it
# --------------------------------------------------------------------------
def _wall_with(head_mm: float, *, stalk_mm: float = 0.0, column_mm: float = 0.0, spacing=(0.7, 0.7, 0.7),
               stalk_radius_mm: float | None = None):  # fmt: skip
    """A flat wall (tissue below z = 0) with a sphere on it, optionally on a stalk (radius
    ``stalk_radius_mm``, default a fifth of the head) or touched on one side by an upright column of
    tissue ``column_mm`` across (a fold seen end-on); gas above."""
    n = 80
    sp = np.asarray(spacing)
    origin = -0.5 * (n - 1) * sp[::-1]
    z, y, x = np.meshgrid(*(origin[::-1][a] + sp[a] * np.arange(n) for a in range(3)), indexing="ij")
    tissue = z < 0
    r = head_mm / 2
    centre_z = stalk_mm + (r if stalk_mm else 0.6 * r)
    tissue |= x**2 + y**2 + (z - centre_z) ** 2 < r**2
    if stalk_mm:
        stalk_r = 0.2 * head_mm if stalk_radius_mm is None else stalk_radius_mm
        tissue |= (x**2 + y**2 < stalk_r**2) & (z < centre_z)
    if column_mm:
        tissue |= (x - (r + 0.5 * column_mm - 0.5)) ** 2 + y**2 < (0.5 * column_mm) ** 2
    from scipy.ndimage import gaussian_filter

    hu = gaussian_filter(np.where(tissue, 40.0, -1000.0), 0.5 / sp[0]).astype(np.float32)
    return Volume(hu, tuple(spacing), tuple(origin)), np.array([0.0, 0.0, centre_z + r])


@pytest.mark.parametrize("head_mm, stalk_mm", [(6.0, 0.0), (10.0, 0.0), (16.0, 0.0), (8.0, 7.0), (14.0, 10.0)])
def test_the_head_diameter_of_a_polyp_on_a_wall_is_its_largest_3d_diameter(head_mm, stalk_mm):
    from latticecad.detection._size import head_diameter_mm

    volume, tip = _wall_with(head_mm, stalk_mm=stalk_mm)
    measured = head_diameter_mm(volume, tip)
    # A sessile head sits 0.6 r above its centre: its widest closed section is a chord below the equator.
    assert measured == pytest.approx(head_mm, abs=1.0)


@pytest.mark.parametrize("head_mm", [4.0, 8.0])
def test_a_head_is_measured_above_its_neck_in_thick_slices(head_mm):
    """2.5 mm slices along a stalk: below the head its sections narrow to the stalk's, then the stalk's
    base, blurred into the wall, closes 12 mm wide. The head ends where the sections narrow."""
    from latticecad.detection import _size

    volume, tip = _wall_with(head_mm, stalk_mm=5.0, stalk_radius_mm=0.8, spacing=(2.5, 0.98, 0.98))
    assert _size.head_diameter_mm(volume, tip) == pytest.approx(head_mm, abs=1.0)


def test_a_faint_stalk_in_a_cuff_of_tissue_is_not_counted_as_head():
    """A stalk thinner than the blur reads below tissue (a dip of the CT down the head's axis); where a
    cuff of tissue (a haustral pocket) hugs its base, the sections there close wide. The head ends at the dip."""
    from latticecad.detection import _size

    n, sp = 70, 0.7
    axis = (np.arange(n) - (n - 1) / 2) * sp
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    rho = np.hypot(x, y)
    hu = np.full(z.shape, -1000.0)
    hu[z < 0] = 40.0
    hu[(rho > 0.8) & (rho < 5.0) & (z >= 0) & (z < 6.0)] = 40.0  # the cuff round the stalk, up to the head
    hu[(rho <= 0.8) & (z >= 0) & (z < 6.0)] = -250.0  # the faint stalk
    head = 4.0
    hu[x**2 + y**2 + (z - 6.0 - head / 2) ** 2 < (head / 2) ** 2] = 40.0
    volume = Volume(hu.astype(np.float32), (sp, sp, sp), (axis[0], axis[0], axis[0]))
    tip = np.array([0.0, 0.0, 6.0 + head])
    assert _size.head_diameter_mm(volume, tip) == pytest.approx(head, abs=1.0)


@pytest.mark.parametrize("head_mm", [10.0, 14.0, 16.0])
def test_a_fold_touching_the_head_does_not_widen_it(head_mm):
    """A column of tissue (a fold seen end-on) touching the head's side: the chords through it run on
    to the column's far side. They are a minority of each section, which an upper quantile of its
    chords leaves out and the longest chord would not."""
    from latticecad.detection._size import head_diameter_mm

    volume, tip = _wall_with(head_mm, column_mm=3.0)
    assert head_diameter_mm(volume, tip) == pytest.approx(head_mm, abs=1.0)


def _tube_with_flat_lesion(diameter_mm: float, *, radius_mm: float = 14.0, height_mm: float = 3.0,
                           spacing=(0.7, 0.7, 0.7)):  # fmt: skip
    """A colon-like tube (gas inside radius ``radius_mm`` about the x axis, tissue outside) with a flat
    lesion on its wall at -y: an ellipsoid plaque ``height_mm`` high, as the phantoms draw one."""
    n = (60, 64, 64)
    sp = np.asarray(spacing)
    origin = -0.5 * (np.array(n[::-1]) - 1) * sp[::-1]
    z, y, x = np.meshgrid(*(origin[::-1][a] + sp[a] * np.arange(n[a]) for a in range(3)), indexing="ij")
    tissue = y**2 + z**2 >= radius_mm**2
    c = height_mm / 0.7  # the generator's flat profile: the top 0.7 of an ellipsoid's half-axis shows
    base_y = -radius_mm
    centre_y = base_y - (height_mm - c)
    tissue |= (x / (diameter_mm / 2)) ** 2 + (z / (diameter_mm / 2)) ** 2 + ((y - centre_y) / c) ** 2 < 1.0
    from scipy.ndimage import gaussian_filter

    hu = gaussian_filter(np.where(tissue, 40.0, -1000.0), 0.5 / sp[0]).astype(np.float32)
    return Volume(hu, tuple(spacing), tuple(origin)), np.array([0.0, base_y + height_mm, 0.0])


@pytest.mark.parametrize("radius_mm", [10.0, 14.0, 20.0])
def test_a_flat_lesion_on_a_curved_wall_is_measured_at_its_visible_width(radius_mm):
    """A low protrusion is measured with its sections bent to the tube as well as straight: either
    way a flat lesion on a tube of any radius measures its width where it leaves the wall."""
    from latticecad.detection import _size

    for diameter in (10.0, 16.0, 20.0):
        volume, tip = _tube_with_flat_lesion(diameter, radius_mm=radius_mm)
        visible = diameter * np.sqrt(1 - 0.3**2)  # the ellipsoid's width where it leaves the wall
        assert _size.head_diameter_mm(volume, tip) == pytest.approx(visible, abs=1.6), diameter


def _haustral_tube_with_flat_lesion(diameter_mm: float, *, radius_mm: float, pocket_mm: float,
                                    period_mm: float = 24.0, height_mm: float = 3.0, spacing_mm: float = 0.7):  # fmt: skip
    """A tube along x whose radius swells by ``pocket_mm`` between haustral folds ``period_mm`` apart
    (radius_mm + pocket_mm cos(2 pi x / period)), with the phantoms' flat lesion at the bottom of the
    pocket at x = 0: the wall round the lesion rises above its rim."""
    n = (64, 64, 70)
    origin = -0.5 * (np.array(n[::-1]) - 1) * spacing_mm
    z, y, x = np.meshgrid(*(origin[::-1][a] + spacing_mm * np.arange(n[a]) for a in range(3)), indexing="ij")
    tissue = y**2 + z**2 >= (radius_mm + pocket_mm * np.cos(2 * np.pi * x / period_mm)) ** 2
    c = height_mm / 0.7
    base_y = -(radius_mm + pocket_mm)
    tissue |= (x / (diameter_mm / 2)) ** 2 + (z / (diameter_mm / 2)) ** 2 + ((y - base_y + height_mm - c) / c) ** 2 < 1.0
    from scipy.ndimage import gaussian_filter

    hu = gaussian_filter(np.where(tissue, 40.0, -1000.0), 0.5 / spacing_mm).astype(np.float32)
    return Volume(hu, (spacing_mm,) * 3, tuple(origin)), np.array([0.0, base_y + height_mm, 0.0])


@pytest.mark.parametrize("radius_mm", [10.0, 14.0, 20.0])
def test_the_elevation_map_measures_a_flat_lesion_at_its_visible_width(radius_mm):
    """On a plain tube the elevation map (the lumen's radius round the tube's axis less a fitted wall)
    measures a flat lesion at its visible width, as the chords do."""
    from latticecad.detection import _size

    for diameter in (8.0, 12.0, 16.0):
        volume, tip = _haustral_tube_with_flat_lesion(diameter, radius_mm=radius_mm, pocket_mm=0.0)
        frame = _size._section_frame(volume, tip, 8.0)
        tube = _size._local_tube(volume, frame.box, frame.box_origin, frame.p, frame.threshold)
        assert tube is not None
        visible = diameter * np.sqrt(1 - 0.3**2)
        assert _size._elevation_diameter(frame, tube) == pytest.approx(visible, abs=1.0), diameter


# At 10 mm a 3 mm pocket is a third of the radius: the bent sections measure 13.7 mm there, the map 12.7.
@pytest.mark.parametrize("radius_mm", [14.0, 20.0])
def test_a_flat_lesion_in_a_deep_haustral_pocket_is_measured_on_its_elevation_map(radius_mm, monkeypatch):
    """In a deep pocket the wall round a 16 mm flat lesion rises above its rim: the straight chords
    barely close (over at most BARELY_CLOSED_MM of depth) and stop 1.5-3 mm short of its visible
    width. The elevation map measures it within 2.3 mm, and the size is never below the chords'."""
    from latticecad.detection import _size

    volume, tip = _haustral_tube_with_flat_lesion(16.0, radius_mm=radius_mm, pocket_mm=3.0)
    visible = 16.0 * np.sqrt(1 - 0.3**2)
    frame = _size._section_frame(volume, tip, 8.0)
    chords, span, _ = _size._widest_section(frame, np.zeros(_size.N_DIRECTIONS), _size.MAX_DEPTH_MM)
    assert span <= _size.BARELY_CLOSED_MM and chords < visible - 1.5
    tube = _size._local_tube(volume, frame.box, frame.box_origin, frame.p, frame.threshold)
    assert _size._elevation_diameter(frame, tube) == pytest.approx(visible, abs=2.3)
    measured = _size.head_diameter_mm(volume, tip)
    assert measured == pytest.approx(visible, abs=2.3)
    monkeypatch.setattr(_size, "BARELY_CLOSED_MM", -1.0)  # the chords alone (straight and bent)
    assert _size.head_diameter_mm(volume, tip) <= measured


def test_the_elevation_map_at_the_extremes():
    """No tube, a point on the axis, a tube without a lesion: no size, and no error."""
    from latticecad.detection import _size

    volume, tip = _haustral_tube_with_flat_lesion(0.1, radius_mm=14.0, pocket_mm=0.0, height_mm=0.01)
    frame = _size._section_frame(volume, np.array([0.0, -14.0, 0.0]), 8.0)
    tube = _size._local_tube(volume, frame.box, frame.box_origin, frame.p, frame.threshold)
    assert np.isnan(_size._elevation_diameter(frame, tube))  # a plain wall: nothing stands in from it
    on_axis = _size._Tube(axis=tube.axis, centre=frame.p.copy(), radius_mm=tube.radius_mm)
    assert _size._elevation_map(frame, on_axis) is None  # the point on the axis: no direction round it


def test_the_tube_curvature_is_the_lumen_radius_across_the_axis_and_none_along_it():
    from latticecad.detection import _size

    volume, _ = _tube_with_flat_lesion(0.1, radius_mm=14.0, height_mm=0.01)  # a plain tube along x
    wall = np.array([0.0, -14.0, 0.0])  # a point on the wall; -y runs into the tissue
    box = np.asarray(volume.data, dtype=np.float32)
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [np.sqrt(0.5), 0.0, np.sqrt(0.5)]])
    tube = _size._local_tube(volume, box, np.zeros(3, int), wall, -480.0)
    assert abs(tube.axis[0]) == pytest.approx(1.0, abs=0.01) and tube.radius_mm == pytest.approx(14.0, rel=0.05)
    assert np.hypot(*tube.centre[1:]) == pytest.approx(0.0, abs=0.5)  # the axis runs through the tube's centre
    kappa = _size._tube_curvature(tube, np.array([0.0, -1.0, 0.0]), dirs)
    assert kappa[0] == pytest.approx(0.0, abs=0.01)  # along the axis: straight
    assert kappa[1] == pytest.approx(_size.TUBE_BEND / 14.0, rel=0.15)  # across it: the circle
    assert kappa[2] == pytest.approx(0.5 * kappa[1], rel=0.05)  # in between: cos^2
    inside = ((np.indices((40, 40, 40)) - 19.5) ** 2).sum(axis=0) < 15**2  # a ball of gas, radius 15 mm
    pocket = Volume(np.where(inside, -1000.0, 40.0).astype(np.float32), (1.0, 1.0, 1.0))
    assert _size._local_tube(pocket, np.asarray(pocket.data), np.zeros(3, int), np.array([19.5, 4.5, 19.5]),
                             -480.0) is None  # fmt: skip
    flat = _size._tube_curvature(None, np.array([0.0, -1.0, 0.0]), dirs)
    assert np.all(flat == 0)  # a round pocket has no tube direction: the sections stay straight


def test_head_diameter_at_the_extremes():
    from latticecad.detection._size import head_diameter_mm

    flat = Volume(np.full((20, 20, 20), 40.0, dtype=np.float32), (1.0, 1.0, 1.0))
    assert np.isnan(head_diameter_mm(flat, (10.0, 10.0, 10.0)))  # constant: no lumen, no head
    volume, tip = _wall_with(8.0)
    assert np.isnan(head_diameter_mm(volume, (np.nan, 0.0, 0.0)))
    assert np.isnan(head_diameter_mm(volume, (1e4, 0.0, 0.0)))  # outside the volume
    gas = Volume(np.full((20, 20, 20), -1000.0, dtype=np.float32), (1.0, 1.0, 1.0))
    assert np.isnan(head_diameter_mm(gas, (10.0, 10.0, 10.0)))  # all gas: nothing protrudes


def test_the_variation_range_covers_every_point_in_turn_and_bad_points_are_named(tmp_path, capsys):
    from latticecad.pipeline.cli import main
    from latticecad.synthetic_phantoms import EXPENSIVE_POINTS, VARIATION_AXES, parse_variation, variation_range

    points = variation_range(40)
    assert points[0] == {} and points[20] == {} and points[:20] == points[20:]  # round again after every point
    covered = {(axis, value) for point in points for axis, value in point.items()}
    every = {(axis, value) for axis, named in VARIATION_AXES.items() for value in list(named)[1:]}
    assert covered == every - EXPENSIVE_POINTS and all(len(p) <= 1 for p in points)
    assert EXPENSIVE_POINTS <= {(a, v) for p in variation_range(40, expensive=True) for a, v in p.items()}
    assert parse_variation(["noise=low_dose", "position = prone"]) == {"noise": "low_dose", "position": "prone"}
    # Checked before any phantom is made; the message names what is wrong.
    for argv, words in ((["noise=loud"], ("loud", "noise")), (["noise"], ("axis=point",)),
                        (["range", "noise=10"], ("range takes no other",)), (["mixed", "noise=10"], ("mixed takes no other",)),
                        (["gantry=tilted"], ("gantry",))):  # fmt: skip
        assert main(["train", "--seeds", "0", "--variation", *argv, "--out", str(tmp_path / "d.json")]) == 1
        err = capsys.readouterr().err
        assert all(w in err for w in words), err
    assert not (tmp_path / "d.json").exists()


def test_mixed_variation_draws_every_axis_at_once_from_the_seed():
    from latticecad.pipeline.cli import _variation_points
    from latticecad.synthetic_phantoms import EXPENSIVE_POINTS, VARIATION_AXES, mixed_variation, variation_options

    points = [mixed_variation(seed) for seed in range(200)]
    assert points == [mixed_variation(seed) for seed in range(200)]  # the same seed, the same point
    sizes = [len(p) for p in points]
    assert 3 <= np.mean(sizes) <= 7 and max(sizes) >= 7  # about half the axes off their default, together
    covered = {(axis, value) for p in points for axis, value in p.items()}
    every = {(axis, value) for axis, named in VARIATION_AXES.items() for value in list(named)[1:]}
    assert covered == every - EXPENSIVE_POINTS  # every point turns up; the costly ones only when asked
    assert EXPENSIVE_POINTS <= {(a, v) for s in range(200) for a, v in mixed_variation(s, expensive=True).items()}
    for p in points[:4]:
        variation_options("tiny", **p)  # drawn combinations are valid phantom option sets (a redundant colon
        # builds a seedless phantom for its natural length: the tiny one is quick)
    args = type("Args", (), {"variation": ["mixed"], "seeds": [5, 6], "expensive": False})()
    assert _variation_points(args) == [mixed_variation(5), mixed_variation(6)]


def test_gas_where_the_field_of_view_cuts_the_flank_is_inside_the_body():
    """A patient wider than the field: the colon against the flank touches the field's edge, yet is inside."""
    hu = np.full((8, 60, 60), -1000.0, dtype=np.float32)
    yy, xx = np.mgrid[0:60, 0:60]
    hu[:, ((yy - 30) / 25.0) ** 2 + ((xx - 40) / 30.0) ** 2 <= 1.0] = 40.0  # the body runs off the right edge
    hu[:, 24:36, 50:60] = -1000.0  # colon gas against the flank, reaching the edge
    body = body_mask(hu, -500.0, spacing_mm=(1.0, 1.0, 1.0))
    assert body[4, 30, 57] and body[4, 30, 52]  # the gas at the edge is inside
    assert not body[4, 2, 2] and not body[4, 30, 5]  # the air around the patient is not
    # A body that only touches the edge at one point encloses nothing beyond it.
    assert not body[4, 5, 59]


def test_tagged_fluid_is_measured_through_the_noise_of_a_low_dose_scan(monkeypatch):
    """60 HU of noise: the seeds' threshold and upper quarter sat on the noise's tail (a 370 HU pool read as
    600 in a phantom, or not at all)."""
    from latticecad.segmentation import _intensity as intensity
    from latticecad.segmentation._intensity import _GasTissue, estimate_tagging

    rng = np.random.default_rng(7)
    hu = np.full((40, 48, 48), 30.0, dtype=np.float32)
    gas = np.zeros(hu.shape, dtype=bool)
    gas[5:35, 8:24, 8:40] = True  # gas above ...
    hu[gas] = -1000.0
    hu[5:35, 24:34, 8:40] = 370.0  # ... a tagged pool (y is down)
    hu += rng.normal(0.0, 60.0, hu.shape).astype(np.float32)
    base = _GasTissue(-1000.0, 30.0, -485.0, 60.0)
    body = np.ones(hu.shape, dtype=bool)
    peak, threshold, seeds = estimate_tagging(hu, gas, body, base, (1.0, 1.0, 1.0))
    assert 330.0 < peak < 420.0 and 150.0 < threshold < 230.0 and seeds.any()
    # Without the median the seeds need 5 noise SDs above tissue and the pool is not taken for tagging at all.
    monkeypatch.setattr(intensity, "NOISY_SD_HU", 1e9)
    assert estimate_tagging(hu, gas, body, base, (1.0, 1.0, 1.0))[0] is None


def test_faint_tagging_is_measured_on_the_fluid_not_on_bone_beside_the_colon():
    """A 230 HU pool and 800 HU bone both within 4 mm of the gas: the estimate read the bone (790 HU), put
    its threshold above the whole pool and the lumen lost its fluid (Dice 0.972 on the faint-tagging point)."""
    from latticecad.segmentation._intensity import _GasTissue, estimate_tagging

    hu = np.full((40, 60, 48), 30.0, dtype=np.float32)
    gas = np.zeros(hu.shape, dtype=bool)
    gas[5:35, 8:24, 8:40] = True  # gas above ...
    hu[gas] = -1000.0
    hu[5:35, 24:30, 8:40] = 230.0  # ... a faint pool (y is down) ...
    hu[5:35, 8:24, 42:47] = 800.0  # ... and bone beyond 2 mm of wall, larger than the pool
    base = _GasTissue(-1000.0, 30.0, -485.0, 5.0)
    body = np.ones(hu.shape, dtype=bool)
    peak, threshold, seeds = estimate_tagging(hu, gas, body, base, (1.0, 1.0, 1.0))
    assert peak == pytest.approx(230.0) and threshold == pytest.approx(130.0)
    assert seeds[20, 26, 20] and not seeds[:, :, 41:].any()
    # Bone alone, behind 3 mm of wall, with no fluid level anywhere: no tagging.
    hu[5:35, 24:30, 8:40] = 30.0
    hu[:, :, 42] = 30.0
    assert estimate_tagging(hu, gas, body, base, (1.0, 1.0, 1.0))[0] is None


def test_faint_tagging_is_told_from_the_wall_where_fat_makes_the_tissue_mode():
    """An obese patient at fine pixels: the ring beside the gas reaches through the thin wall into fat, and the
    tissue mode reads -68 HU. The wall (40 HU) then passed for faint tagging, the threshold fell to -8 HU and
    the 210 HU pools were lost (lumen Dice 0.976 on a mixed study)."""
    from latticecad.segmentation._intensity import WALL_FLOOR_HU, _GasTissue, estimate_tagging

    hu = np.full((40, 60, 48), -100.0, dtype=np.float32)  # fat
    hu[3:37, 6:36, 6:42] = 40.0  # the wall, 2 voxels thick
    gas = np.zeros(hu.shape, dtype=bool)
    gas[5:35, 8:24, 8:40] = True
    hu[gas] = -1000.0
    hu[5:35, 24:34, 8:40] = 210.0  # a faint pool under the gas (y is down)
    base = _GasTissue(-1000.0, -68.0, -534.0, 5.0)
    peak, threshold, seeds = estimate_tagging(hu, gas, np.ones(hu.shape, dtype=bool), base, (1.0, 1.0, 1.0))
    assert peak == pytest.approx(210.0) and threshold == pytest.approx(0.5 * (WALL_FLOOR_HU + 210.0))
    assert seeds[20, 26, 20] and not seeds[20, 7, 20] and not seeds[4, 10, 20]  # the pool, not the wall


def test_the_tagged_level_pools_regions_so_bone_under_a_thin_wall_does_not_set_it():
    from latticecad.segmentation._intensity import pooled_level_hu

    rng = np.random.default_rng(0)
    pools = [rng.normal(210.0, 5.0, n) for n in (2000, 12000, 3000)]
    bone = [rng.normal(600.0, 40.0, 5000), rng.normal(700.0, 40.0, 600)]  # a quarter of the voxels, the brightest
    values = np.concatenate(pools + bone)
    region_of = np.concatenate([np.full(v.size, k) for k, v in enumerate(pools + bone)])
    assert float(np.median(values[values >= np.percentile(values, 75)])) > 550.0  # the pooled upper quarter: bone
    assert pooled_level_hu(values, region_of) == pytest.approx(213.0, abs=5.0)  # each pool's upper quarter
    assert pooled_level_hu(np.array([5.0]), np.array([3])) == 5.0  # one voxel, one region
    with pytest.raises(ValueError, match="at least one value"):
        pooled_level_hu(np.zeros(0), np.zeros(0, int))


def test_an_obese_phantom_with_faint_tagging_at_fine_pixels_keeps_its_fluid():
    from latticecad.synthetic_phantoms import make_phantom, variation_options

    phantom = make_phantom(3, "tiny", **variation_options("tiny", habitus="obese", tagging="faint", pixel_spacing="0.98"))
    result = find_colon_lumen(phantom.volume)
    truth = phantom.truth.masks.lumen | phantom.truth.masks.tagged_fluid
    dice = 2 * np.count_nonzero(result.mask & truth) / (result.mask.sum() + truth.sum())
    assert result.model.tissue_hu < 0.0  # the fat-dominated mode this test is about
    assert 190.0 < result.model.tagged_hu < 270.0 and dice > 0.997  # before: 0.994 (and 0.968 with bone's level)
