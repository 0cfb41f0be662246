"""Volume stores for volumes larger than memory: OME-Zarr multiscale of cells, written slab by slab."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from conftest import shared_data
from latticecad.rendering import Volume
from latticecad.rendering.store import StoreError, open_volume_store, volume_slabs, write_volume_store

ROTATED = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # index x runs along LPS y


def _halved_reference(data: np.ndarray) -> np.ndarray:
    """2x2x2 means, odd edges repeating their last voxel, rounded: voxel by voxel, in float64."""
    out = np.empty(tuple(-(-n // 2) for n in data.shape))
    for k, j, i in np.ndindex(out.shape):
        block = [data[min(2 * k + a, data.shape[0] - 1), min(2 * j + b, data.shape[1] - 1), min(2 * i + c, data.shape[2] - 1)]
                 for a in (0, 1) for b in (0, 1) for c in (0, 1)]  # fmt: skip
        out[k, j, i] = np.mean(np.asarray(block, dtype=np.float64))
    return np.rint(out)


@pytest.fixture(scope="module")
def volume():
    rng = np.random.default_rng(3)
    data = rng.integers(-1024, 2000, (37, 21, 45)).astype(np.int16)  # odd sizes: edges repeat
    return Volume(data, (1.5, 0.7, 0.8), (-10.0, 20.0, 300.0), ROTATED)


@pytest.fixture(scope="module")
def store(volume, tmp_path_factory):
    return write_volume_store(tmp_path_factory.mktemp("s") / "v.zarr", volume, cell_voxels=8)


def test_levels_are_the_volume_and_its_rounded_two_by_two_means(volume, store):
    assert store.shapes[0] == volume.shape and store.levels == len(store.shapes)
    assert max(store.shapes[-1]) <= 8 < max(store.shapes[-2])  # down to the level that fits one cell
    level = np.asarray(volume.data)
    for k in range(store.levels):
        got = store.read_level(k)
        np.testing.assert_array_equal(got.data, level)
        assert got.data.dtype == np.int16
        # Geometry: a coarse voxel's centre is the centre of the fine voxels it averages.
        fine = volume.index_to_lps(np.array([[0.0, 0.0, 0.0]]) + (2**k - 1) / 2.0)[0]
        np.testing.assert_allclose(got.index_to_lps(np.zeros((1, 3)))[0], fine, atol=1e-9)
        np.testing.assert_allclose(got.spacing_mm, np.array(volume.spacing_mm) * 2**k)
        np.testing.assert_allclose(got.direction, volume.direction)
        level = _halved_reference(level).astype(np.int16)


def test_cell_min_max_covers_the_ghost_voxels_and_the_octree_reduces_it(volume, store):
    data = np.asarray(volume.data)
    minmax = store.min_max(0)
    assert minmax.shape == (5, 3, 6, 2) == store.cells(0) + (2,)
    for cz, cy, cx in np.ndindex(minmax.shape[:3]):
        block = data[max(8 * cz - 1, 0) : 8 * cz + 9, max(8 * cy - 1, 0) : 8 * cy + 9, max(8 * cx - 1, 0) : 8 * cx + 9]
        assert tuple(minmax[cz, cy, cx]) == (block.min(), block.max())
    tree = store.min_max_octree(0)
    assert tree[0] is minmax and tree[-1].shape[:3] == (1, 1, 1)
    assert tuple(tree[-1][0, 0, 0]) == (data.min(), data.max())
    for parent, child in zip(tree[1:], tree[:-1], strict=True):  # every node bounds its children
        for idx in np.ndindex(child.shape[:3]):
            p = parent[tuple(i // 2 for i in idx)]
            assert p[0] <= child[idx][0] and child[idx][1] <= p[1]


def test_a_cell_is_read_with_its_neighbours_ghost_voxels_and_clamped_at_the_faces(volume, store):
    padded = np.pad(np.asarray(volume.data), 1, mode="edge")
    for cell in [(0, 0, 0), (2, 1, 3), (4, 2, 5)]:
        got = store.read_cell(0, cell)
        lo = [8 * c for c in cell]  # in the padded array, the ghost voxel before the cell
        hi = [min(8 * (c + 1), n) + 2 for c, n in zip(cell, volume.shape, strict=True)]
        np.testing.assert_array_equal(got, padded[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]])
    assert store.read_cell(0, (1, 1, 1), ghost=0).shape == (8, 8, 8)
    with pytest.raises(StoreError, match=r"cell \(5, 0, 0\) is outside level 0's \(5, 3, 6\) cells"):
        store.read_cell(0, (5, 0, 0))


def test_the_store_is_ome_zarr_as_viewers_read_it(store):
    models = pytest.importorskip("ome_zarr_models", reason="ome-zarr-models (the test extra) validates NGFF metadata")
    import zarr

    image = models.open_ome_zarr(zarr.open_group(str(store.path), mode="r"))
    (multiscale,) = image.attributes.multiscales
    assert [a.name for a in multiscale.axes] == ["z", "y", "x"] and {a.unit for a in multiscale.axes} == {"millimeter"}
    for k, dataset in enumerate(multiscale.datasets):
        scale, translation = dataset.coordinateTransformations
        np.testing.assert_allclose(scale.scale, np.array(store.spacing_mm) * 2**k)
        # A rotated volume: NGFF 0.4 cannot say so, the translation is in the volume's own frame.
        np.testing.assert_allclose(translation.translation, (2**k - 1) / 2 * np.array(store.spacing_mm))
        assert zarr.open_array(str(store.path / dataset.path), mode="r").chunks == (8, 8, 8)


def test_the_writer_reads_a_slab_at_a_time_and_never_the_whole_volume(volume, tmp_path):
    class Recording:
        def __init__(self, inner):
            self.inner, self.asked = inner, []
            for name in ("shape", "dtype", "spacing_mm", "origin_lps_mm", "direction"):
                setattr(self, name, getattr(inner, name))

        def read_slab(self, z0, z1):
            self.asked.append((z0, z1))
            return self.inner.read_slab(z0, z1)

    source = Recording(volume_slabs(volume))
    seen = []
    store = write_volume_store(tmp_path / "v.zarr", source, cell_voxels=8, progress=lambda done, total: seen.append((done, total)))
    assert source.asked == [(0, 9), (7, 17), (15, 25), (23, 33), (31, 37)]  # 8 slices and the ghost slices
    assert seen[-1][0] == seen[-1][1] == sum(-(-s[0] // 8) for s in store.shapes) and len(seen) == seen[-1][1]
    np.testing.assert_array_equal(store.read_level(0).data, volume.data)


def test_identity_geometry_puts_the_lps_origin_in_the_ngff_translation(tmp_path):
    v = Volume(np.zeros((4, 4, 4), np.uint8), (2.0, 1.0, 0.5), (10.0, 20.0, 30.0))
    write_volume_store(tmp_path / "v.zarr", v, cell_voxels=8)
    attrs = json.loads((tmp_path / "v.zarr" / ".zattrs").read_text())
    (translation,) = [t for t in attrs["multiscales"][0]["datasets"][0]["coordinateTransformations"] if t["type"] == "translation"]
    assert translation["translation"] == [30.0, 20.0, 10.0]  # (z, y, x)
    assert attrs["latticecad"]["origin_lps_mm"] == [10.0, 20.0, 30.0]


def test_single_voxel_constant_and_nan_volumes(tmp_path):
    one = write_volume_store(tmp_path / "one.zarr", Volume(np.full((1, 1, 1), 7, np.int16), (1.0, 1.0, 1.0)), cell_voxels=8)
    assert one.shapes == ((1, 1, 1),) and tuple(one.min_max(0)[0, 0, 0]) == (7.0, 7.0)
    assert one.read_cell(0, (0, 0, 0)).shape == (3, 3, 3) and np.all(one.read_cell(0, (0, 0, 0)) == 7)
    data = np.zeros((16, 8, 8), np.float32)
    data[:9] = np.nan  # the first cell and its ghost slice into the second: NaN only in the first
    data[12, 3, 3] = 5.0
    nan = write_volume_store(tmp_path / "nan.zarr", Volume(data, (1.0, 1.0, 1.0)), cell_voxels=8)
    assert np.isnan(nan.min_max(0)[0, 0, 0]).all()  # nothing a transfer function can show
    assert tuple(nan.min_max(0)[1, 0, 0]) == (0.0, 5.0)  # NaN ghost slice ignored
    assert tuple(nan.min_max_octree(0)[-1][0, 0, 0]) == (0.0, 5.0)


def test_bad_input_names_what_was_expected_and_leaves_nothing_half_written(volume, tmp_path):
    out = tmp_path / "v.zarr"
    with pytest.raises(StoreError, match="holds uint8, int16, uint16, float32 values, got int64"):
        write_volume_store(out, Volume(np.zeros((2, 2, 2), np.int64), (1.0, 1.0, 1.0)))
    with pytest.raises(StoreError, match=r"cell_voxels must be in \[8, 512\], got 4"):
        write_volume_store(out, volume, cell_voxels=4)

    class Failing:
        shape, dtype = volume.shape, np.dtype(np.int16)
        spacing_mm, origin_lps_mm, direction = volume.spacing_mm, volume.origin_lps_mm, volume.direction

        def read_slab(self, z0, z1):
            if z0 > 10:
                raise OSError("the disk went away (a test)")
            return np.asarray(volume.data[z0:z1])

    with pytest.raises(OSError, match="the disk went away"):
        write_volume_store(out, Failing(), cell_voxels=8)
    assert list(tmp_path.iterdir()) == []  # no store, no staging folder
    first = write_volume_store(out, volume, cell_voxels=8)
    with pytest.raises(StoreError, match="exists; pass overwrite=True"):
        write_volume_store(out, Volume(np.zeros((3, 3, 3), np.int16), (1.0, 1.0, 1.0)))
    assert open_volume_store(out).shapes == first.shapes  # untouched
    assert write_volume_store(out, Volume(np.zeros((3, 3, 3), np.int16), (1.0, 1.0, 1.0)), overwrite=True).shapes == ((3, 3, 3),)
    (tmp_path / "plain").mkdir()
    with pytest.raises(StoreError, match="not a Zarr group"):
        open_volume_store(tmp_path / "plain")
    with pytest.raises(StoreError, match="no volume store here"):
        open_volume_store(tmp_path / "missing.zarr")
    import zarr

    zarr.open_group(str(tmp_path / "other.zarr"), mode="w", zarr_format=2).attrs["x"] = 1
    with pytest.raises(StoreError, match="without latticecad's store attributes"):
        open_volume_store(tmp_path / "other.zarr")


def test_a_dicom_series_read_by_slabs_is_the_series_read_whole_tilt_and_spacings_corrected():
    from latticecad.pipeline import load_dicom_study
    from latticecad.pipeline._dicom_io import DicomSeriesSlabs

    ge = shared_data("dcm_qa_ct_GE")  # tilted 18.5 degrees, 4 mm then 7 mm slices
    whole = load_dicom_study(ge).volume
    source = DicomSeriesSlabs(ge)
    assert source.shape == whole.shape and source.dtype == whole.data.dtype
    assert source.spacing_mm == whole.spacing_mm and source.origin_lps_mm == whole.origin_lps_mm
    pieces = np.concatenate([source.read_slab(z, min(z + 5, source.shape[0])) for z in range(0, source.shape[0], 5)])
    np.testing.assert_array_equal(pieces, whole.data)


def test_convert_writes_a_store_of_a_nifti_and_a_dicom_folder(tmp_path, capsys):
    from latticecad.pipeline import load_dicom_study
    from latticecad.pipeline._volume_io import read_nifti, volume_slab_source
    from latticecad.pipeline.cli import main

    nifti = shared_data("totalsegmentator_example/example_ct.nii.gz")
    source = volume_slab_source(nifti)
    np.testing.assert_array_equal(source.read_slab(0, source.shape[0]), read_nifti(nifti).data.astype(source.dtype))
    assert main(["convert", str(nifti), str(tmp_path / "ab.zarr")]) == 0
    assert "2 levels (122x101x112, 61x51x56)" in capsys.readouterr().out
    ge = tmp_path / "ge"
    shutil.copytree(shared_data("dcm_qa_ct_GE"), ge)
    assert main(["convert", str(ge), str(tmp_path / "ge.zarr"), "--cell-voxels", "32"]) == 0
    out = capsys.readouterr()
    assert "37 voxels (int16), cells of 32^3" in out.out and "6/6 slabs" in out.err.replace("\r", "\n")
    store = open_volume_store(tmp_path / "ge.zarr")
    np.testing.assert_array_equal(store.read_level(0).data, load_dicom_study(ge).volume.data)
    assert main(["convert", str(ge), str(tmp_path / "ge.zarr")]) == 1  # exists: refused, --force replaces
    assert "exists" in capsys.readouterr().err
    assert main(["convert", str(ge), str(tmp_path / "ge.zarr"), "--force"]) == 0


@pytest.fixture(scope="module")
def smooth_store(tmp_path_factory):
    from scipy import ndimage

    rng = np.random.default_rng(1)
    data = ndimage.gaussian_filter(rng.normal(0.0, 1.0, (20, 26, 30)), 2.0)
    volume = Volume((data / data.std() * 400 + 100).astype(np.int16), (1.3, 0.9, 1.0), (5.0, -3.0, 2.0), ROTATED)
    return volume, write_volume_store(tmp_path_factory.mktemp("c") / "v.zarr", volume, cell_voxels=8)


def _cameras(volume):
    from latticecad.rendering import Camera, orbit_camera

    centre = volume.index_to_lps(np.array([[10.0, 13.0, 15.0]]))[0]
    corner = volume.index_to_lps(np.array([[19.0, 25.0, 29.0]]))[0]
    return {
        "outside": orbit_camera(volume, azimuth_deg=30, elevation_deg=20, size=(14, 12)),
        "orthographic": orbit_camera(volume, azimuth_deg=-50, elevation_deg=70, size=(14, 12), projection="orthographic"),
        "inside": Camera(tuple(centre), tuple(centre + [10.0, 3.0, 2.0]), width=14, height=12, fov_y_deg=90),
        "at a corner": Camera(tuple(corner), tuple(centre), width=14, height=12, fov_y_deg=60),
    }


#: The cameras every cell-order test runs on; the other two (orthographic, at a corner) in the slow set.
CELL_CAMERAS = ["outside", "inside", pytest.param("orthographic", marks=pytest.mark.slow),
                pytest.param("at a corner", marks=pytest.mark.slow)]


@pytest.mark.parametrize("camera_name", CELL_CAMERAS)
def test_casting_cell_by_cell_in_layers_is_the_in_core_image(smooth_store, camera_name):
    from latticecad.rendering import RenderSettings, ShadingModel, render_reference, transfer_function_preset
    from latticecad.rendering.renderers._bricked import render_cells_reference

    volume, store = smooth_store
    camera = _cameras(volume)[camera_name]
    tf = transfer_function_preset("ct-soft-tissue")
    for settings in (RenderSettings(0.5, 0.99), RenderSettings(0.5, 1.0, shading=ShadingModel()),
                     RenderSettings(0.01, 0.9), RenderSettings(4.0, 1.0)):  # fmt: skip
        if settings.step_voxels < 0.05 and camera_name != "outside":
            continue  # the tiny step once is enough (many samples), on fewer rays
        view = camera if settings.step_voxels >= 0.05 else replace(camera, width=5, height=4)
        want = render_reference(volume, tf, view, settings=settings)
        got = render_cells_reference(store, tf, view, settings=settings)
        np.testing.assert_allclose(got.image, want.image, rtol=0, atol=1e-12)
        assert got.stats["samples"] == want.stats["samples"]  # the same samples, none twice, none lost


def test_every_ray_meets_its_cells_in_increasing_layers(smooth_store):
    from latticecad.rendering._scene import index_frame
    from latticecad.rendering.renderers._bricked import cell_layers

    volume, store = smooth_store
    _, a_inv, origin = index_frame(volume)
    for camera in _cameras(volume).values():
        layers = cell_layers(store.cells(0), camera, volume, store.cell_voxels)
        o, d = (x.reshape(-1, 3) for x in camera.rays())
        o, d = (o - origin) @ a_inv.T, d @ a_inv.T
        t = np.linspace(0.0, 80.0, 4000)
        for ray in range(0, len(o), 7):
            p = o[ray] + t[:, None] * d[ray]
            inside = np.all((p >= 0) & (p <= np.array(volume.shape[::-1]) - 1), axis=1)
            cells = np.floor(p[inside] / store.cell_voxels).astype(int)
            met = layers[cells[:, 2], cells[:, 1], cells[:, 0]]
            changes = met[1:][np.any(cells[1:] != cells[:-1], axis=1)]
            assert np.all(np.diff(np.r_[met[:1], changes]) >= 1)


def test_empty_cells_are_skipped_unread_and_opacity_extremes_hold(smooth_store, monkeypatch):
    from latticecad.rendering import RenderSettings, render_reference, transfer_function_from_points
    from latticecad.rendering.renderers._bricked import render_cells_reference

    volume, store = smooth_store
    camera = _cameras(volume)["outside"]
    nothing = transfer_function_from_points("nothing", [(-2000, 0, 0, 0, 0), (4000, 0, 0, 0, 0)])
    empty = render_cells_reference(store, nothing, camera)
    assert not empty.image.any() and empty.stats["cells_read"] == 0 and empty.stats["cells_skipped_empty"] > 0
    # Only the brightest values visible: the cells whose ghost-grown range stays below are never read.
    bright = transfer_function_from_points("bright", [(-2000, 0, 0, 0, 0), (700, 0, 0, 0, 0), (701, 1, 1, 1, 1),
                                                      (4000, 1, 1, 1, 1)])  # fmt: skip
    reads = []
    real = type(store).read_cell
    monkeypatch.setattr(type(store), "read_cell", lambda self, *a, **k: reads.append(a) or real(self, *a, **k))
    got = render_cells_reference(store, bright, camera, settings=RenderSettings(0.5, 1.0))
    assert 0 < len(reads) == got.stats["cells_read"] < np.prod(store.cells(0))
    assert all(store.min_max(0)[cell][1] > 700 for _, cell in reads)
    np.testing.assert_allclose(got.image, render_reference(volume, bright, camera, settings=RenderSettings(0.5, 1.0)).image,
                               rtol=0, atol=1e-12)  # fmt: skip
    assert got.image[..., 3].max() == pytest.approx(1.0)  # opacity 1: opaque where it is hit


def test_the_cell_renderer_refuses_what_it_does_not_define(smooth_store):
    from latticecad.rendering import RenderSettings, transfer_function_preset
    from latticecad.rendering.errors import RenderError
    from latticecad.rendering.renderers._bricked import render_cells_reference

    volume, store = smooth_store
    tf, camera = transfer_function_preset("ct-bone"), _cameras(volume)["outside"]
    with pytest.raises(RenderError, match="classification='post'"):
        render_cells_reference(store, tf, camera, settings=RenderSettings(classification="pre"))
    with pytest.raises(RenderError, match="level 9 is not in the store's levels 0..2"):
        render_cells_reference(store, tf, camera, level=9)


@pytest.mark.parametrize("camera_name", CELL_CAMERAS)
def test_the_opencl_cell_caster_is_the_cell_by_cell_definition_in_float32(smooth_store, camera_name):
    from latticecad.rendering import RenderSettings, ShadingModel, transfer_function_preset
    from latticecad.rendering.renderers._bricked import render_cells, render_cells_reference

    volume, store = smooth_store
    camera = _cameras(volume)[camera_name]
    tf = transfer_function_preset("ct-soft-tissue")
    for settings in (RenderSettings(0.5, 0.99), RenderSettings(0.5, 1.0, shading=ShadingModel()),
                     RenderSettings(3.0, 0.9), RenderSettings(0.5, 0.5)):  # fmt: skip
        want = render_cells_reference(store, tf, camera, settings=settings)
        # Without skipping inside the cells: every segment taken, by exactly one cell.
        plain = render_cells(store, tf, camera, settings=replace(settings, ess_block=0))
        np.testing.assert_allclose(plain.image, want.image, rtol=0, atol=5e-5)
        assert plain.stats["samples"] == want.stats["samples"]
        # Skipping each cell's empty 4^3 bricks (the default): the same image from fewer samples.
        got = render_cells(store, tf, camera, settings=settings)
        np.testing.assert_allclose(got.image, want.image, rtol=0, atol=5e-5)
        assert got.stats["samples"] <= want.stats["samples"]


def test_the_opencl_cell_caster_skips_cells_hidden_behind_opaque_ones_and_reads_no_empty_one(smooth_store, monkeypatch):
    from latticecad.rendering import OpenCLRayCaster, RenderSettings, transfer_function_from_points
    from latticecad.rendering.renderers._bricked import render_cells

    volume, store = smooth_store
    camera = _cameras(volume)["outside"]
    opaque = transfer_function_from_points("opaque", [(-2000, 1, 1, 1, 1), (4000, 1, 1, 1, 1)])
    settings = RenderSettings(0.5, 0.99)
    got = render_cells(store, opaque, camera, settings=settings)
    assert got.stats["cells_hidden"] > 0 and got.stats["cells_read"] + got.stats["cells_hidden"] <= np.prod(store.cells(0))
    incore = OpenCLRayCaster(volume).render(opaque, camera, settings)
    np.testing.assert_allclose(got.image, incore.image, rtol=0, atol=5e-5)
    nothing = transfer_function_from_points("nothing", [(-2000, 0, 0, 0, 0), (4000, 0, 0, 0, 0)])
    monkeypatch.setattr(type(store), "read_cell", lambda *a, **k: pytest.fail("an empty cell was read"))
    empty = render_cells(store, nothing, camera)
    assert not empty.image.any() and empty.stats["cells_read"] == 0


def test_a_small_memory_budget_evicts_cells_and_keeps_the_image(smooth_store):
    from latticecad.rendering import RenderSettings, transfer_function_preset
    from latticecad.rendering.errors import RenderError
    from latticecad.rendering.renderers._bricked import StoreRenderer, render_cells

    volume, store = smooth_store
    cameras = _cameras(volume)
    tf, settings = transfer_function_preset("ct-soft-tissue"), RenderSettings(0.5, 0.99)
    roomy = StoreRenderer(store)
    first = roomy.render(tf, cameras["outside"], settings)
    again = roomy.render(tf, cameras["outside"], settings)
    assert first.stats["chunk_misses"] == np.prod(store.cells(0)) and again.stats["chunk_misses"] == 0  # warm
    assert again.stats["cells_read"] == 0 and again.stats["device_hits"] == first.stats["cells_read"]
    np.testing.assert_array_equal(again.image, first.image)
    # The frame's buffers and 100 kB: room for about half the 48 cells on the device (10^3 voxels with their
    # ghost voxels) with their bricks, and on the host for the 27 chunks a cell is made of and the copies
    # in flight.
    from latticecad.rendering.renderers._bricked import FRAME_BYTES_PER_PIXEL, WORKING_SHARE

    camera = cameras["outside"]
    budget_mb = (camera.width * camera.height * FRAME_BYTES_PER_PIXEL + 100_000) / (1 - WORKING_SHARE) / 2**20
    tight = StoreRenderer(store, memory_budget_mb=budget_mb)
    frames = [tight.render(tf, view, settings) for view in (camera, cameras["orthographic"], camera)]
    np.testing.assert_array_equal(frames[0].image, first.image)  # the same casts, in the same order
    np.testing.assert_array_equal(frames[2].image, first.image)
    for frame in frames:
        s = frame.stats
        assert 0 < s["device_slots"] < np.prod(store.cells(0))
        held = s["image_bytes"] + s["device_pool_bytes"] + s["device_brick_bytes"] + s["host_peak_bytes"]
        assert s["device_brick_bytes"] > 0 and held <= budget_mb * 2**20
    assert frames[2].stats["cells_read"] > 0  # evicted from the device by the other view's cells: sent again
    with pytest.raises(RenderError, match="cannot hold the 14x12 image, one cell of 10\\^3 on the device"):
        render_cells(store, tf, camera, settings=settings, memory_budget_mb=0.01)


def test_the_host_chunk_cache_puts_cells_together_as_the_store_reads_them_within_its_budget(volume, store):
    from latticecad.rendering.store import ChunkCache

    roomy = ChunkCache(store, 10**9)
    for cell in np.ndindex(store.cells(0)):
        for ghost in (0, 1, 2):
            np.testing.assert_array_equal(roomy.cell(0, cell, ghost), store.read_cell(0, cell, ghost))
    assert roomy.misses == np.prod(store.cells(0)) and roomy.bytes_read == volume.data.nbytes  # each chunk once
    small = ChunkCache(store, 4 * 8**3 * 2)  # four chunks
    for cell in np.ndindex(store.cells(0)):
        np.testing.assert_array_equal(small.cell(0, cell, 1), store.read_cell(0, cell, 1))
    assert small.peak_bytes <= 4 * 8**3 * 2 and small.misses > roomy.misses  # evicted, read again


def test_render_casts_a_store_within_its_budget_as_the_in_core_caster_does(smooth_store, tmp_path, capsys):
    from PIL import Image

    from latticecad.pipeline.cli import main
    from latticecad.pipeline._volume_io import read_nifti
    from latticecad.pipeline._artefacts import write_nifti

    volume, store = smooth_store
    common = ["--preset", "ct-soft-tissue", "--size", "40", "32", "--azimuth", "30", "--elevation", "20"]
    assert main(["render", str(store.path), *common, "--out", str(tmp_path / "cells.png"), "--memory-budget-mb", "1"]) == 0
    out = capsys.readouterr().out
    assert "budget 1 MB" in out and "cells: " in out and "render: " in out
    nifti = tmp_path / "v.nii.gz"
    write_nifti(volume, nifti)
    np.testing.assert_array_equal(read_nifti(nifti).data, volume.data)
    assert main(["render", str(nifti), *common, "--out", str(tmp_path / "in_core.png")]) == 0
    cells, in_core = (np.asarray(Image.open(tmp_path / f"{n}.png")).astype(int) for n in ("cells", "in_core"))
    assert np.abs(cells - in_core).max() <= 1  # one 8-bit level: float32 rounding
    for extra, why in ((["--lattice", "bcc"], "--lattice bcc is not for a volume store"),
                       (["--level", "7"], "--level 7: the store has levels 0..2")):  # fmt: skip
        assert main(["render", str(store.path), *common, "--out", str(tmp_path / "x.png"), *extra]) == 1
        assert why in capsys.readouterr().err
    assert main(["render", str(nifti), *common, "--out", str(tmp_path / "x.png"), "--memory-budget-mb", "5"]) == 1
    assert "are for a volume store" in capsys.readouterr().err


def test_a_labelled_store_casts_only_the_cells_of_the_chosen_labels(smooth_store, tmp_path, capsys):
    from PIL import Image

    from latticecad.pipeline._artefacts import write_nifti
    from latticecad.pipeline.cli import main
    from latticecad.rendering import RenderSettings, transfer_function_preset
    from latticecad.rendering.renderers._bricked import render_cells

    volume, _ = smooth_store
    labels = np.zeros(volume.shape, np.uint8)
    labels[2:6, 3:7, 4:9] = 1  # inside cell (0, 0, 0) and its neighbours' ghost voxels
    labels[12:20, 18:26, 20:30] = 2
    store = write_volume_store(tmp_path / "l.zarr", volume, cell_voxels=8, labels=Volume(labels, volume.spacing_mm))
    assert store.label_values == (1, 2)
    # Per cell and label, by brute force over the ghost-grown cell.
    for want in ([1], [2], [1, 2]):
        brute = np.zeros(store.cells(0), bool)
        for cell in np.ndindex(brute.shape):
            box = tuple(slice(max(8 * c - 1, 0), 8 * c + 9) for c in cell)
            brute[cell] = np.isin(labels[box], want).any()
        np.testing.assert_array_equal(store.cells_holding(want), brute)
    camera = _cameras(volume)["outside"]
    tf = transfer_function_preset("ct-soft-tissue")
    every = render_cells(store, tf, camera, settings=RenderSettings(0.5, 1.0))
    only = render_cells(store, tf, camera, settings=RenderSettings(0.5, 1.0), labels=[2])
    assert 0 < only.stats["cells_read"] <= store.cells_holding([2]).sum() < every.stats["cells_read"]
    assert only.image[..., 3].sum() < every.image[..., 3].sum()
    with pytest.raises(StoreError, match=r"no label 5; the store's labels are \[1, 2\]"):
        store.cells_holding([5])
    # The command line: convert with a label volume, render one label.
    write_nifti(volume, tmp_path / "v.nii.gz")
    write_nifti(Volume(labels, volume.spacing_mm, volume.origin_lps_mm, volume.direction), tmp_path / "labels.nii.gz")
    assert main(["convert", str(tmp_path / "v.nii.gz"), str(tmp_path / "c.zarr"), "--cell-voxels", "8",
                 "--labels", str(tmp_path / "labels.nii.gz")]) == 0  # fmt: skip
    assert "labels [1, 2]" in capsys.readouterr().out
    common = ["--preset", "ct-soft-tissue", "--size", "14", "12", "--azimuth", "30", "--elevation", "20", "--ert", "1"]
    assert main(["render", str(tmp_path / "c.zarr"), *common, "--labels", "2", "--out", str(tmp_path / "two.png")]) == 0
    assert f"cells: {only.stats['cells_read']} read" in capsys.readouterr().out
    assert np.asarray(Image.open(tmp_path / "two.png")).any()


def test_the_level_of_detail_takes_the_coarsest_level_whose_voxels_still_cover_a_pixel(smooth_store):
    from latticecad.rendering import Camera, RenderSettings, orbit_camera, transfer_function_preset
    from latticecad.rendering.renderers._bricked import StoreRenderer, auto_level

    volume, store = smooth_store
    near = orbit_camera(volume, azimuth_deg=30, elevation_deg=20, size=(64, 64))
    assert auto_level(store, near) == 0  # 64 pixels over a 30 mm volume: pixels smaller than voxels
    far = orbit_camera(volume, azimuth_deg=30, elevation_deg=20, size=(16, 16), zoom=0.1)
    level = auto_level(store, far)
    # By the definition: at the box's point nearest the eye a pixel spans the level's voxel, not the next's.
    corners = volume.index_to_lps(np.array([[k, j, i] for k in (0, 19) for j in (0, 25) for i in (0, 29)], float))
    eye = np.asarray(far.position_lps_mm)
    d = np.linalg.norm(corners - eye, axis=1).min()  # the nearest corner: the eye is outside, off every face
    footprint = 2 * d * np.tan(np.radians(far.fov_y_deg) / 2) / far.height
    finest = min(volume.spacing_mm)
    assert level >= 1 and 2**level * finest <= footprint * 1.05
    assert level == store.levels - 1 or footprint < 2 ** (level + 1) * finest
    centre = volume.index_to_lps(np.array([[9.5, 12.5, 14.5]]))[0]
    inside = Camera(tuple(centre), tuple(centre + [1.0, 0.0, 0.0]), width=8, height=8)
    assert auto_level(store, inside) == 0  # the eye inside the volume
    ortho = orbit_camera(volume, size=(4, 4), projection="orthographic")
    assert auto_level(store, ortho) >= 2  # 4 pixels over the whole volume
    result = StoreRenderer(store).render(transfer_function_preset("ct-soft-tissue"), far, RenderSettings(), level="auto")
    assert result.stats["level"] == level and result.image.shape == (16, 16, 4)


def test_the_store_keeps_each_padded_cells_brick_ranges_as_the_renderer_defines_them(volume, store):
    from latticecad.rendering.renderers._raycaster import build_minmax_bricks
    from latticecad.rendering.store import BRICK_VOXELS, ChunkCache

    cache = ChunkCache(store, 10**8)
    assert store.brick_voxels == BRICK_VOXELS
    for level in range(store.levels):
        for cell in np.ndindex(store.cells(level)):  # partial cells too: their zeros past the volume count
            want = build_minmax_bricks(cache.padded_cell(level, cell), BRICK_VOXELS)
            got = cache.padded_cell_bricks(level, cell)
            np.testing.assert_array_equal(got[..., 0], want.minimum)
            np.testing.assert_array_equal(got[..., 1], want.maximum)


@pytest.mark.parametrize("kept", [True, False], ids=["ranges kept in the store", "ranges found on the device"])
def test_a_cells_bricks_on_the_device_are_the_hosts_and_never_skip_a_visible_one(smooth_store, kept):
    import pyopencl as cl

    from latticecad.rendering import RenderSettings, transfer_function_from_points, transfer_function_preset
    from latticecad.rendering.renderers._bricked import StoreRenderer
    from latticecad.rendering.renderers._raycaster import (BRICK_EMPTY, TABLE_SIZE, MinMaxBricks, build_minmax_bricks,
                                                           classify_bricks)  # fmt: skip

    volume, store = smooth_store
    if not kept:  # a store written without them (or bricks of another size): the device finds them
        store = replace(store, brick_voxels=0, _bricks=())
    camera = _cameras(volume)["outside"]
    renderer = StoreRenderer(store)
    settings = RenderSettings(0.5, 0.99, ess_block=4)
    # A window over part of the values: some bricks empty, some not; then another, to classify again.
    band = transfer_function_from_points("band", [(-2000, 0, 0, 0, 0), (250, 0, 0, 0, 0), (300, 1, 1, 1, 0.4),
                                                  (4000, 1, 1, 1, 0.4)])  # fmt: skip
    for tf in (band, transfer_function_preset("ct-bone")):
        stats = renderer.render(tf, camera, settings).stats
        if tf is band:  # the first frame reads every cell; the second finds them resident
            assert (stats["cells_with_stored_bricks"] == stats["cells_read"] > 0) == kept
        (pool,) = renderer._pools.values()
        side, bricks, slots = pool["side"], -(-(pool["side"] - 1) // 4), pool["slots"]
        queue = renderer.backend.queue
        blocks = np.empty((slots, side, side, side), store.dtype)
        ranges = np.empty((slots, bricks, bricks, bricks, 2), np.float32)
        skip = np.empty((slots, bricks, bricks, bricks), np.uint8)
        for buffer, host in ((pool["buffer"], blocks), (pool["ranges"], ranges), (pool["skip"], skip)):
            cl.enqueue_copy(queue, host, buffer)
        step = settings.step_mm(volume)
        lo, hi, table = tf.table(TABLE_SIZE, step_mm=step)
        scale = (TABLE_SIZE - 1) / (hi - lo)
        assert pool["resident"]
        for slot in pool["resident"].values():
            want = build_minmax_bricks(blocks[slot], 4)
            np.testing.assert_array_equal(ranges[slot, ..., 0], want.minimum)
            np.testing.assert_array_equal(ranges[slot, ..., 1], want.maximum)
            host_empty = classify_bricks(want, lo, scale, table[:, 3], settings.ert_threshold) == BRICK_EMPTY
            wider = MinMaxBricks(4, want.minimum - 1.0 / scale, want.maximum + 1.0 / scale)  # one entry each side
            assert not (skip[slot].astype(bool) & ~host_empty).any()  # a brick skipped is empty by the host's rule
            wide_empty = classify_bricks(wider, lo, scale, table[:, 3], settings.ert_threshold) == BRICK_EMPTY
            np.testing.assert_array_equal(skip[slot].astype(bool), wide_empty)
        if tf is band:  # the test means something: some bricks skipped, some not
            held = list(pool["resident"].values())
            assert 0 < skip[held].sum() < skip[held].size


def test_chunks_read_from_their_files_are_zarrs_chunks_fill_missing_ones_and_name_a_broken_one(volume, store, tmp_path):
    from latticecad.rendering.store import ChunkCache, _ChunkFiles

    copy = tmp_path / "copy.zarr"
    shutil.copytree(store.path, copy)
    opened = open_volume_store(copy)
    files = _ChunkFiles.for_array(opened._arrays[0])
    assert files is not None  # latticecad's own layout is read from the files
    for index in np.ndindex(opened.cells(0)):
        want = np.asarray(opened._arrays[0][tuple(slice(c * 8, (c + 1) * 8) for c in index)])
        got = files.read(index)
        assert got.shape == want.shape and not got.flags.writeable  # edge chunks cut; the cache's copy is shared
        np.testing.assert_array_equal(got, want)
    (copy / "0" / "0" / "0" / "0").unlink()  # a chunk without a file holds the fill value, as zarr reads it
    np.testing.assert_array_equal(files.read((0, 0, 0)), np.asarray(opened._arrays[0][:8, :8, :8]))
    assert not files.read((0, 0, 0)).any()
    (copy / "0" / "0" / "0" / "1").write_bytes(b"not a blosc frame")
    with pytest.raises(StoreError, match=r"0/0/0/1: the chunk does not decode"):
        ChunkCache(opened, 10**6).chunk(0, (0, 0, 1))
    meta = json.loads((copy / "0" / ".zarray").read_text())
    meta["filters"] = [{"id": "delta", "dtype": "<i2"}]  # a layout latticecad does not write: zarr reads it
    (copy / "0" / ".zarray").write_text(json.dumps(meta))
    assert _ChunkFiles.for_array(open_volume_store(copy)._arrays[0]) is None


def test_a_frame_marking_cache_keeps_the_first_blocks_a_frame_reads_where_lru_would_keep_none(store):
    from latticecad.rendering.store import ChunkCache

    order = list(np.ndindex(store.cells(0)))  # every frame reads the cells in this order, more than it holds
    held = 4
    lru, framed = ChunkCache(store, held * 8**3 * 2), ChunkCache(store, held * 8**3 * 2)
    for _ in range(3):
        framed.begin_frame()
        before = (lru.hits, framed.hits)
        for cell in order:
            np.testing.assert_array_equal(framed.chunk(0, cell), lru.chunk(0, cell))
        assert framed.bytes_held <= held * 8**3 * 2
    assert lru.hits == 0  # each block dropped before the frame comes back to it
    assert framed.hits - before[1] == held and framed.hits == 2 * held  # the first four, from the second frame on
    # Cells put together from chunks share them with their neighbours: such frames stay plain LRU.
    shared = ChunkCache(store, 27 * 8**3 * 2)
    shared.begin_frame(keep_first=False)
    for cell in order:
        shared.cell(0, cell, 1)
    lru_shared = ChunkCache(store, 27 * 8**3 * 2)
    for cell in order:
        lru_shared.cell(0, cell, 1)
    assert shared.hits == lru_shared.hits > 0 and shared.misses == lru_shared.misses


def test_bricks_of_huge_values_are_classified_not_overflowed(tmp_path):
    """A float store whose values run past int's range where scaled to the table (1e30): a brick holding
    them is sampled where the transfer function shows its values (the conversion is clamped first)."""
    import pyopencl as cl

    from latticecad.rendering import RenderSettings, orbit_camera, transfer_function_from_points
    from latticecad.rendering.renderers._bricked import StoreRenderer, render_cells_reference

    data = np.zeros((12, 12, 12), np.float32)
    data[2:6, 2:6, 2:6] = 1e30
    volume = Volume(data, (1.0, 1.0, 1.0))
    store = write_volume_store(tmp_path / "huge.zarr", volume, cell_voxels=8)
    tf = transfer_function_from_points("top", [(0, 0, 0, 0, 0), (50, 0, 0, 0, 0), (100, 1, 1, 1, 1)])
    camera = orbit_camera(volume, azimuth_deg=20, elevation_deg=10, size=(16, 16))
    for kept in (True, False):  # the store's ranges, and the device's own
        renderer = StoreRenderer(store if kept else replace(store, brick_voxels=0, _bricks=()))
        got = renderer.render(tf, camera, RenderSettings(0.5, 0.99, ess_block=4))
        (pool,) = renderer._pools.values()
        skip = np.empty(pool["slots"] * 3**3, np.uint8)  # (8 + 2)^3 cells: 3 bricks of 4 a side
        cl.enqueue_copy(renderer.backend.queue, skip, pool["skip"])
        slot = pool["resident"][(0, (0, 0, 0))]
        assert skip[slot * 27] == 0  # the brick at the cell's corner holds the 1e30 voxels
        want = render_cells_reference(store, tf, camera, settings=RenderSettings(0.5, 0.99))
        np.testing.assert_allclose(got.image, want.image, rtol=0, atol=5e-5)
        assert got.image[..., 3].max() > 0.5
