"""HDF5 and Zarr volumes (xct2kg.stack.open_volume): same detections as the TIFF, voxel size
from the file's metadata, lazy z slabs, and bad paths as one-line errors (exit 2)."""

import pickle

import h5py
import numpy as np
import pytest
import tifffile
import zarr

from xct2kg.cli import main
from xct2kg.errors import InputError
from xct2kg.io import read_table
from xct2kg.stack import LazyVolume, open_volume, parse_volume_path

from ._common import reference_touching

VOXEL_UM = 2.5  # the physical voxel size written into every container (micrometres)


@pytest.fixture(scope="module")
def volumes(tmp_path_factory):
    """One rendered 48 x 56 x 52 uint16 volume as TIFF, DXchange HDF5, Zarr and OME-Zarr."""
    from synthetic.render import Imaging, plan_render, write_stack

    pk = reference_touching()
    dmin = pk.diameter
    lo = np.array([1.3, 0.4, 2.2])
    shape_xyz = np.array([52, 56, 48])
    plan = plan_render(pk, voxels_per_diameter=12.0, crop=(lo, lo + shape_xyz * dmin / 12.0))
    d = tmp_path_factory.mktemp("vol")
    tif = d / "s.tif"
    write_stack(plan, tif, imaging=Imaging(blur=1.0, snr=10.0, dtype="uint16"), seed=5,
                progress=False)
    vol = tifffile.imread(tif)
    h5 = d / "scan.h5"
    with h5py.File(h5, "w") as f:
        f.create_dataset("/exchange/data", data=vol, chunks=(8,) + vol.shape[1:])
        f.create_dataset("/exchange/dark", data=np.zeros((2, 4, 4), np.uint16))
        px = f.create_dataset("/measurement/instrument/detector/pixel_size", data=VOXEL_UM)
        px.attrs["units"] = "micrometer"
    plain = d / "plain.zarr"
    z = zarr.create_array(str(plain), shape=vol.shape, chunks=(8,) + vol.shape[1:],
                          dtype=vol.dtype)
    z[:] = vol
    ome = d / "img.ome.zarr"
    root = zarr.open_group(str(ome), mode="w")
    root.create_array("0", data=vol, chunks=(8,) + vol.shape[1:])
    root.create_array("1", data=vol[::2, ::2, ::2].copy())
    root.attrs["multiscales"] = [{
        "version": "0.4",
        "axes": [{"name": a, "type": "space", "unit": "micrometer"} for a in "zyx"],
        "datasets": [
            {"path": "0", "coordinateTransformations": [
                {"type": "scale", "scale": [VOXEL_UM, VOXEL_UM, VOXEL_UM]}]},
            {"path": "1", "coordinateTransformations": [
                {"type": "scale", "scale": [2 * VOXEL_UM] * 3}]}]}]
    return {"tif": tif, "h5": h5, "zarr": plain, "ome": ome, "vol": vol}


def _detect(spec, out, capsys, *extra):
    rc = main(["detect", str(spec), "--diameter", "12", "--out", str(out), "--quiet", *extra])
    err = capsys.readouterr().err
    assert rc == 0, err
    return read_table(out)


def test_hdf5_and_zarr_give_the_same_table_as_the_tiff(volumes, tmp_path, capsys):
    ref = _detect(volumes["tif"], tmp_path / "tif.csv", capsys)
    assert len(ref["x"]) > 10
    for name, spec in [("h5", f"{volumes['h5']}:/exchange/data"), ("h5auto", volumes["h5"]),
                       ("zarr", volumes["zarr"]), ("ome", volumes["ome"])]:
        got = _detect(spec, tmp_path / f"{name}.csv", capsys)
        assert set(got) == set(ref), name
        for col in ref:
            np.testing.assert_array_equal(got[col], ref[col], err_msg=f"{name}: {col}")


def test_chunked_detection_reads_hdf5_slabs(volumes, tmp_path, capsys):
    # the lazy view goes through the slab scheduler (pickled for processes) unchanged
    whole = _detect(volumes["tif"], tmp_path / "a.csv", capsys, "--chunk-slices", "24")
    slabs = _detect(f"{volumes['h5']}:/exchange/data", tmp_path / "b.csv", capsys,
                    "--chunk-slices", "24")
    for col in whole:
        np.testing.assert_array_equal(slabs[col], whole[col], err_msg=col)


def test_voxel_size_and_lazy_views(volumes):
    vol = volumes["vol"]
    for spec in (volumes["h5"], volumes["ome"]):
        st = open_volume(spec)
        assert isinstance(st.data, LazyVolume)
        assert st.voxel_size == pytest.approx((VOXEL_UM,) * 3, rel=1e-12)
        assert st.metadata["units"] == "micrometer"
        assert st.data.shape == vol.shape and st.data.dtype == vol.dtype
        view = st.data[10:20, 5:, :30]
        assert isinstance(view, LazyVolume) and view.shape == (10, vol.shape[1] - 5, 30)
        np.testing.assert_array_equal(np.asarray(view), vol[10:20, 5:, :30])
        np.testing.assert_array_equal(view[3], vol[13, 5:, :30])
        np.testing.assert_array_equal(pickle.loads(pickle.dumps(view))[...],
                                      vol[10:20, 5:, :30])
    assert open_volume(volumes["zarr"]).voxel_size is None  # not stated: not guessed
    # attributes on the dataset win over the detector group
    with h5py.File(volumes["h5"], "a") as f:
        f["/exchange/data"].attrs["element_size_um"] = [3.0, 2.0, 2.0]
    try:
        assert open_volume(volumes["h5"]).voxel_size == (3.0, 2.0, 2.0)
    finally:
        with h5py.File(volumes["h5"], "a") as f:
            del f["/exchange/data"].attrs["element_size_um"]


def test_path_parsing():
    assert parse_volume_path.__doc__
    with pytest.raises(InputError, match="no such file"):
        parse_volume_path("/nonexistent/scan.h5:/exchange/data")


@pytest.fixture
def bad_files(tmp_path, volumes):
    notb = tmp_path / "text.h5"
    notb.write_text("not hdf5")
    two = tmp_path / "two.h5"
    with h5py.File(two, "w") as f:
        f["a"] = np.zeros((4, 4, 4), np.uint8)
        f["b"] = np.zeros((4, 4, 4), np.uint8)
        f["flat"] = np.zeros((4, 4), np.uint8)
        f["text"] = np.array([b"x"] * 8).reshape(2, 2, 2)
    empty = tmp_path / "empty.zarr"
    zarr.open_group(str(empty), mode="w")
    return {"text": notb, "two": two, "empty": empty, "h5": volumes["h5"]}


@pytest.mark.parametrize("spec, message", [
    ("{h5}:/exchange/missing", "no dataset '/exchange/missing'"),
    ("{h5}:/exchange", "it is a group"),
    ("{text}", "not a readable HDF5"),
    ("{two}", "several 3-D datasets"),
    ("{two}:/flat", "expected a 3-D"),
    ("{two}:/text", "not a grey-level image"),
    ("{empty}", "no 3-D arrays"),
    ("{empty}:nothing", "no array 'nothing'"),
    ("{h5}.missing.h5:/x", "no such file"),
])
def test_bad_paths_one_line_exit_2(bad_files, tmp_path, capsys, spec, message):
    spec = spec.format(**bad_files)
    out = tmp_path / "c.csv"
    rc = main(["detect", spec, "--diameter", "12", "--out", str(out), "--quiet"])
    _, err = capsys.readouterr()
    assert rc == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], err
    assert not out.exists()


def test_stepped_slices_of_lazy_volumes_read_only_those_slices(volumes):
    """``vol[::k]`` (the chunked detection's grey-level sample) reads the k-th slices
    straight from the dataset (it read the whole volume before), same values as numpy."""
    from xct2kg.stack import read_block

    for key in ("h5", "zarr"):
        lv = open_volume(volumes[key]).data
        np.testing.assert_array_equal(lv[::5], volumes["vol"][::5])
        np.testing.assert_array_equal(lv[2:40:3, ::2, 1::4], volumes["vol"][2:40:3, ::2, 1::4])
        np.testing.assert_array_equal(read_block(lv, np.s_[::7]), volumes["vol"][::7])


def _rss_file_kib() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("RssFile:"):
                return int(line.split()[1])
    pytest.skip("no RssFile in /proc/self/status")


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/status"), reason="Linux only")
def test_read_block_does_not_keep_the_stack_resident(tmp_path):
    """Reading a memory-mapped stack block by block through one long-lived memmap keeps
    every page it touched in the process's RSS (the 150,000-bead run: +2.5 GiB);
    :func:`read_block` copies and releases them. 24 MiB stack; the plain read is the
    control (it must grow by most of the stack, or the measurement is meaningless)."""
    from xct2kg.stack import read_block, read_stack

    vol = (np.arange(96 * 256 * 512, dtype=np.uint32) % 65521).astype(np.uint16)
    tifffile.imwrite(tmp_path / "big.tif", vol.reshape(96, 256, 512))
    mib = 96 * 256 * 512 * 2 / 2**20
    data = read_stack(tmp_path / "big.tif").data
    assert isinstance(data, np.memmap)
    r0 = _rss_file_kib()
    total = 0
    for z0 in range(0, 96, 16):
        blk = read_block(data, np.s_[z0:z0 + 16])
        assert blk.base is None or not isinstance(blk.base, np.memmap)
        total += int(blk[::7, ::13, ::11].sum())
    grown_block = (_rss_file_kib() - r0) / 1024
    for z0 in range(0, 96, 16):
        total -= int(np.asarray(data[z0:z0 + 16])[::7, ::13, ::11].sum())
    grown_plain = (_rss_file_kib() - r0) / 1024
    assert total == 0                        # same voxels both ways
    assert grown_plain > 0.7 * mib           # the control: a plain read keeps them
    assert grown_block < 0.1 * mib
