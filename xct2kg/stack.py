"""Lazy reading of volumes (TIFF stacks, TIFF slice folders, HDF5, Zarr) with their voxel size.

:func:`open_volume` is the one reader of a volume *specification* (what the CLI's ``stack``
argument holds): ``STACK.tif``, a folder of 2-D TIFF slices, ``scan.h5`` or
``scan.h5:/exchange/data`` (HDF5, e.g. DXchange / NeXus), ``scan.zarr`` or
``scan.zarr:path/in/group`` (Zarr v2/v3; OME-Zarr multiscales give level 0). HDF5 and Zarr
data are read lazily: indexing reads only the requested z slab.

A stack written by ``xct2kg render`` has ``STACK.json`` beside it (format
``xct2kg.stack/1``: shape, dtype, voxel size, grey levels, affine map, imaging parameters,
seed) and ``STACK.truth.csv`` + ``.json``. Other TIFF stacks (ImageJ hyperstacks, plain
multi-page TIFF) are read too; the voxel size then comes from the ImageJ ``spacing`` and the
resolution tags.

Arrays are ``(z, y, x)``; voxel ``i`` covers ``[i - 0.5, i + 0.5)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .errors import InputError
from .io import read_json

__all__ = ["LazyVolume", "Stack", "VolumePath", "open_volume", "parse_volume_path",
           "read_block", "read_stack", "stack_sidecar_path", "truth_path"]


def _file_mapping(a):
    """The ``mmap.mmap`` behind a memory-mapped array or a view of one, else None."""
    import mmap

    while a is not None:
        m = getattr(a, "_mmap", None)
        if isinstance(m, mmap.mmap):
            return m
        if isinstance(a, mmap.mmap):
            return a
        a = getattr(a, "base", None)
    return None


def read_block(volume, key=Ellipsis, dtype=None) -> np.ndarray:
    """Read part of a (possibly lazy) volume into memory, without growing the process's RSS.

    A memory-mapped stack keeps every page it has been read through resident *in the
    process* (they count in its RSS) for as long as the mapping lives: reading a 2.5 GiB
    stack through one long-lived memmap, block by block, ends with 2.5 GiB more RSS although
    each block was dropped. This copies ``volume[key]`` and then tells the kernel that the
    mapping's pages are not needed (``madvise(MADV_DONTNEED)``; the data stay in the page
    cache, a later read maps them again). HDF5 / Zarr views (:class:`LazyVolume`) and
    in-memory arrays are simply indexed.

    Parameters
    ----------
    volume : array-like (z, y, x)
        A memmap, a :class:`LazyVolume` or an array.
    key : index
        What to read (any numpy index).
    dtype : numpy dtype, optional
        Convert to this dtype.

    Returns
    -------
    numpy.ndarray
        A new array that owns its memory (never a view of the file).
    """
    m = _file_mapping(volume)
    part = volume[key]
    if isinstance(part, LazyVolume):  # reading it makes a new array already
        out = np.asarray(part, dtype=dtype)
    else:
        out = np.array(part, dtype=dtype, copy=True)
    if m is not None and hasattr(m, "madvise"):
        import mmap

        try:
            m.madvise(mmap.MADV_DONTNEED)
        except (OSError, ValueError):  # a closed or private mapping: nothing to release
            pass
    return out


class Stack(NamedTuple):
    """A lazily read image stack.

    Attributes
    ----------
    data : (nz, ny, nx) array
        A read-only ``numpy.memmap`` for uncompressed contiguous stacks (no data read until
        indexed), else the array read into memory.
    voxel_size : (dz, dy, dx) tuple of float or None
        In ``metadata["units"]`` (physical units of the source packing for rendered stacks).
    metadata : dict
        The ``STACK.json`` sidecar when present, else what the TIFF tags say (``units``,
        ``source``).
    """

    data: Any
    voxel_size: tuple[float, float, float] | None
    metadata: dict


def _stem(path: str | Path) -> str:
    """``STACK.tif`` / ``STACK.tiff`` -> ``STACK``; any other name is its own stem."""
    path = Path(path)
    return str(path.with_suffix("") if path.suffix.lower() in (".tif", ".tiff") else path)


def stack_sidecar_path(path: str | Path) -> Path:
    """``STACK.tif`` -> ``STACK.json`` (the one rule for a stack's file names)."""
    return Path(_stem(path) + ".json")


def truth_path(path: str | Path) -> Path:
    """``STACK.tif`` -> ``STACK.truth.csv`` (read it with :func:`xct2kg.packing.read_packing`;
    its sidecar is ``STACK.truth.json``)."""
    return Path(_stem(path) + ".truth.csv")


def _tag_voxel_size(tif) -> tuple[tuple[float, float, float] | None, str | None]:
    page = tif.pages[0]
    ij = tif.imagej_metadata or {}
    dx = dy = None
    try:
        xr = page.tags["XResolution"].value
        yr = page.tags["YResolution"].value
        dx = xr[1] / xr[0] if xr[0] else None
        dy = yr[1] / yr[0] if yr[0] else None
    except KeyError:
        pass
    shaped = {}
    if not ij and getattr(tif, "shaped_metadata", None):
        shaped = tif.shaped_metadata[0] or {}
    dz = ij.get("spacing", shaped.get("spacing"))
    unit = ij.get("unit", shaped.get("unit"))
    if dx is None or dy is None:
        return None, unit
    if dz is None:
        dz = dx
    return (float(dz), float(dy), float(dx)), unit


def _declared_pages(tif) -> int | None:
    """Number of z slices the file's ImageJ or shaped metadata says it holds, if any."""
    try:
        if tif.is_imagej and tif.imagej_metadata and "images" in tif.imagej_metadata:
            return int(tif.imagej_metadata["images"])
        if tif.is_shaped and tif.shaped_metadata:
            shp = tif.shaped_metadata[0].get("shape")
            if shp and len(shp) >= 3:
                return int(np.prod(shp[:-2]))
    except Exception:  # metadata we cannot interpret: do not guess
        return None
    return None


def read_stack(path: str | Path, sidecar: str | Path | None = None) -> Stack:
    """Open a TIFF stack lazily.

    Parameters
    ----------
    path : path-like
        ``STACK.tif``.
    sidecar : path-like, optional
        Metadata JSON (default ``STACK.json`` beside it, used when present).

    Returns
    -------
    Stack
        ``(data, voxel_size, metadata)``; ``data`` is a read-only memmap when the file
        allows it.

    Raises
    ------
    InputError
        Missing file, not a TIFF, not a 3-D single-channel stack, sidecar shape mismatch.
    """
    import tifffile

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    import logging

    # tifffile logs (not raises) what it cannot parse; we turn that into one clear error,
    # so its messages are held back while the header is read.
    log = logging.getLogger("tifffile")
    level = log.level
    log.setLevel(logging.CRITICAL + 1)
    try:
        try:
            tif = tifffile.TiffFile(path)
        except (tifffile.TiffFileError, ValueError, OSError) as exc:
            raise InputError(f"{path}: not a readable TIFF ({exc})") from None
        with tif:
            series = tif.series[0]
            shape = tuple(series.shape)
            tag_vs, unit = _tag_voxel_size(tif)
            declared = _declared_pages(tif)
            n_pages = len(tif.pages)
    finally:
        log.setLevel(level)
    if declared is not None and n_pages < declared:
        raise InputError(f"{path}: truncated TIFF ({n_pages} of {declared} slices readable)")
    try:
        data = tifffile.memmap(path, mode="r")
    except (ValueError, OSError):
        try:
            data = tifffile.imread(path)
        except (tifffile.TiffFileError, ValueError, OSError, IndexError) as exc:
            raise InputError(f"{path}: truncated or unreadable TIFF data "
                             f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
                             ) from None
    data = np.squeeze(data) if data.ndim > 3 else data
    if data.ndim == 2:
        data = data[None]
    if data.ndim != 3:
        raise InputError(f"{path}: expected a 3-D (z, y, x) stack, got shape {shape}")
    side = Path(sidecar) if sidecar is not None else stack_sidecar_path(path)
    if side.exists():
        meta = read_json(side)
        if tuple(meta.get("shape_zyx", data.shape)) != tuple(data.shape):
            raise InputError(f"{side}: shape {meta.get('shape_zyx')} does not match the "
                             f"stack's {list(data.shape)}")
        vs = meta.get("voxel_size")
        voxel_size = tuple(float(v) for v in vs) if vs is not None else tag_vs
    else:
        meta = {"units": unit, "source": {"kind": "tiff", "path": str(path)}}
        voxel_size = tag_vs
    return Stack(data, voxel_size, meta)


# ----------------------------------------------------------------------------- volume paths
HDF5_SUFFIXES = (".h5", ".hdf5", ".hdf", ".he5", ".nxs", ".nx5", ".cxi")
ZARR_SUFFIXES = (".zarr", ".ome.zarr")
TIFF_SUFFIXES = (".tif", ".tiff")
#: DXchange / APS convention for the reconstructed or raw data set of a scan file.
DXCHANGE_DATA = "/exchange/data"
_DXCHANGE_PIXEL = "/measurement/instrument/detector/pixel_size"


class VolumePath(NamedTuple):
    """A parsed volume specification (see :func:`parse_volume_path`).

    Attributes
    ----------
    path : Path
        The file or folder on disk.
    kind : {"tiff", "tiff_folder", "hdf5", "zarr"}
    key : str or None
        Dataset / array path inside an HDF5 or Zarr container (None: found automatically).
    """

    path: Path
    kind: str
    key: str | None


def _is_zarr_dir(path: Path) -> bool:
    return any((path / f).exists() for f in ("zarr.json", ".zarray", ".zgroup"))


def parse_volume_path(spec: str | Path) -> VolumePath:
    """Split ``FILE[:INTERNAL/PATH]`` and tell the format (the one place that does).

    ``scan.h5:/exchange/data`` -> (``scan.h5``, "hdf5", ``/exchange/data``). A colon is taken
    as the separator only after an HDF5 or Zarr suffix, so ordinary paths are left alone.

    Raises
    ------
    InputError
        The file or folder does not exist, or an internal path is given for a TIFF.
    """
    text = str(spec)
    path, key = Path(text), None
    if not path.exists():
        low = text.lower()
        for suf in HDF5_SUFFIXES + ZARR_SUFFIXES:
            k = low.find(suf + ":")
            if k >= 0:
                path, key = Path(text[:k + len(suf)]), text[k + len(suf) + 1:] or None
                break
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        kind = "zarr" if (path.name.lower().endswith(ZARR_SUFFIXES) or _is_zarr_dir(path)) \
            else "tiff_folder"
    elif path.name.lower().endswith(HDF5_SUFFIXES):
        kind = "hdf5"
    elif path.name.lower().endswith(TIFF_SUFFIXES):
        kind = "tiff"
    else:
        import h5py

        kind = "hdf5" if h5py.is_hdf5(path) else "tiff"
    if key is not None and kind not in ("hdf5", "zarr"):
        raise InputError(f"{spec}: an internal dataset path is only for HDF5 or Zarr files")
    return VolumePath(path, kind, key)


class LazyVolume:
    """A 3-D ``(z, y, x)`` view of an HDF5 dataset or Zarr array, read only when indexed.

    Slicing with steps of 1 returns another lazy view (so a crop stays lazy); any other
    index, ``numpy.asarray`` or ``v[...]`` reads the voxels. Picklable: the file is opened
    again in the process that reads it (dask process / distributed workers).

    Parameters
    ----------
    source : VolumePath
        With the resolved internal path in ``key``.
    shape, dtype :
        Of the full dataset (after dropping leading length-1 axes).
    region : tuple of 3 slices, optional
        The part of the dataset this view shows.
    """

    def __init__(self, source: VolumePath, shape, dtype, lead=0, region=None):
        self.source = source
        self._full = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)
        self._lead = int(lead)
        self._region = region or tuple(slice(0, n) for n in self._full)
        self._ds = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_ds"] = None
        return state

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(s.stop - s.start for s in self._region)

    @property
    def ndim(self) -> int:
        return 3

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def __len__(self) -> int:
        return self.shape[0]

    def _dataset(self):
        if self._ds is None:
            self._ds = _open_dataset(self.source)[0]
        return self._ds

    def _read(self, region):
        ds = self._dataset()
        out = np.asarray(ds[(0,) * self._lead + tuple(region)])
        return out

    def __getitem__(self, key):
        if not isinstance(key, tuple):
            key = (key,)
        if any(k is Ellipsis for k in key):
            i = next(i for i, k in enumerate(key) if k is Ellipsis)
            key = key[:i] + (slice(None),) * (3 - len(key) + 1) + key[i + 1:]
        key = key + (slice(None),) * (3 - len(key))
        if len(key) != 3:
            raise IndexError(f"too many indices for a 3-D volume: {key!r}")
        if all(isinstance(k, slice) and k.step in (None, 1) for k in key):
            region = []
            for k, r in zip(key, self._region):
                a, b, _ = k.indices(r.stop - r.start)
                region.append(slice(r.start + a, r.start + max(a, b)))
            return LazyVolume(self.source, self._full, self.dtype, self._lead, tuple(region))
        if all(isinstance(k, slice) and (k.step is None or k.step > 0) for k in key):
            # stepped slices (e.g. every 22nd slice for the grey levels): read only those
            region = []
            for k, r in zip(key, self._region):
                a, b, st = k.indices(r.stop - r.start)
                region.append(slice(r.start + a, r.start + max(a, b), st))
            return self._read(tuple(region))
        # anything else: read the region of this view, then index it in memory
        return self._read(self._region)[key]

    def __array__(self, dtype=None, copy=None):
        a = self._read(self._region)
        return a.astype(dtype) if dtype is not None else a

    def __repr__(self) -> str:
        return (f"LazyVolume({self.source.path}:{self.source.key}, shape={self.shape}, "
                f"dtype={self.dtype})")


def _h5_datasets(f) -> list[str]:
    import h5py

    found = []
    f.visititems(lambda name, obj: found.append("/" + name)
                 if isinstance(obj, h5py.Dataset) and obj.ndim >= 3 else None)
    return found


def _zarr_arrays(group) -> list[str]:
    import zarr

    return sorted(name for name, obj in group.members(max_depth=None)
                  if isinstance(obj, zarr.Array) and obj.ndim >= 3)


def _check_shape(src, shape, dtype):
    """Number of leading length-1 axes to drop; InputError unless 3-D numeric."""
    shape = tuple(shape)
    lead = 0
    while len(shape) - lead > 3 and shape[lead] == 1:
        lead += 1
    if len(shape) - lead != 3:
        raise InputError(f"{src}: expected a 3-D (z, y, x) dataset, got shape {shape}")
    if not (np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)):
        raise InputError(f"{src}: dataset type {dtype} is not a grey-level image")
    return lead


def _open_dataset(src: VolumePath):
    """(dataset, resolved key, container attrs and voxel size) of an HDF5 or Zarr source."""
    if src.kind == "hdf5":
        import h5py

        try:
            f = h5py.File(src.path, "r")
        except OSError as exc:
            raise InputError(f"{src.path}: not a readable HDF5 file ({exc})") from None
        key = src.key
        if key is None:
            cands = [DXCHANGE_DATA] if DXCHANGE_DATA in f else _h5_datasets(f)
            if len(cands) != 1:
                raise InputError(f"{src.path}: {'no' if not cands else 'several'} 3-D "
                                 f"datasets{': ' + ', '.join(cands[:6]) if cands else ''}; "
                                 f"name one as {src.path}:/path/to/data")
            key = cands[0]
        obj = f.get(key)
        if not isinstance(obj, h5py.Dataset):
            raise InputError(f"{src.path}: no dataset {key!r} in the file"
                             + (" (it is a group)" if obj is not None else ""))
        return obj, key, f
    import zarr

    try:
        root = zarr.open(str(src.path), mode="r")
    except Exception as exc:  # noqa: BLE001 - zarr raises many types for a bad store
        raise InputError(f"{src.path}: not a readable Zarr store ({exc})") from None
    key = src.key.strip("/") if src.key else None
    obj = root
    if key:
        if not isinstance(root, zarr.Group):
            raise InputError(f"{src.path}: is a single array, has no member {key!r}")
        try:
            obj = root[key]
        except KeyError:
            raise InputError(f"{src.path}: no array {key!r} in the store") from None
    if isinstance(obj, zarr.Group):
        ms = _multiscales(obj)
        if ms is not None:
            level0 = ms["datasets"][0]["path"]
            key = f"{key}/{level0}" if key else level0
            obj = obj[level0]
        else:
            cands = _zarr_arrays(obj)
            if len(cands) != 1:
                raise InputError(f"{src.path}: {'no' if not cands else 'several'} 3-D arrays"
                                 f"{': ' + ', '.join(cands[:6]) if cands else ''}; name one "
                                 f"as {src.path}:path/to/array")
            key = f"{key}/{cands[0]}" if key else cands[0]
            obj = obj[cands[0]]
    return obj, key or "", root


def _multiscales(group):
    attrs = dict(group.attrs)
    ms = attrs.get("multiscales") or (attrs.get("ome") or {}).get("multiscales")
    if isinstance(ms, list) and ms and ms[0].get("datasets"):
        return ms[0]
    return None


def _scale_of(transforms) -> np.ndarray | None:
    scale = None
    for t in transforms or []:
        if t.get("type") == "scale" and "scale" in t:
            s = np.asarray(t["scale"], float)
            scale = s if scale is None else scale * s
    return scale


def _ome_voxel_size(root, key):
    """(dz, dy, dx), unit from the OME-Zarr multiscales metadata of level ``key``'s group."""
    import zarr

    parent, _, name = key.rpartition("/")
    group = root[parent] if parent else root
    if not isinstance(group, zarr.Group):
        return None, None
    ms = _multiscales(group)
    if ms is None:
        return None, None
    ds = next((d for d in ms["datasets"] if d.get("path") == name), None)
    if ds is None:
        return None, None
    scale = _scale_of(ds.get("coordinateTransformations"))
    glob = _scale_of(ms.get("coordinateTransformations"))
    if scale is None:
        return None, None
    if glob is not None:
        scale = scale * glob
    axes = ms.get("axes") or []
    units = {a.get("unit") for a in axes[-3:] if isinstance(a, dict)} - {None}
    return tuple(float(v) for v in scale[-3:]), (units.pop() if len(units) == 1 else None)


def _attr_voxel_size(attrs):
    """Voxel size stated in a dataset's attributes: (dz, dy, dx) or None, unit."""
    for name in ("voxel_size", "element_size_um", "pixel_size", "spacing", "resolution"):
        if name in attrs:
            v = np.atleast_1d(np.asarray(attrs[name], float)).ravel()
            if v.size == 1:
                v = np.repeat(v, 3)
            if v.size >= 3 and np.all(np.isfinite(v[-3:])) and np.all(v[-3:] > 0):
                unit = "micrometer" if name == "element_size_um" else attrs.get("units",
                                                                              attrs.get("unit"))
                return tuple(float(x) for x in v[-3:]), _text(unit)
    return None, None


def _text(v):
    if v is None:
        return None
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    if isinstance(v, np.ndarray):
        return _text(v.ravel()[0]) if v.size else None
    return str(v)


def _dxchange_voxel_size(f):
    """DXchange detector pixel size (a reconstruction's voxel is taken as isotropic)."""
    obj = f.get(_DXCHANGE_PIXEL)
    if obj is None:
        return None, None
    try:
        v = float(np.asarray(obj[()]).ravel()[0])
    except (TypeError, ValueError, IndexError):
        return None, None
    if not (np.isfinite(v) and v > 0):
        return None, None
    return (v, v, v), _text(obj.attrs.get("units", obj.attrs.get("unit")))


def open_volume(spec: str | Path) -> Stack:
    """Open any supported volume lazily: TIFF stack or folder, HDF5 dataset, Zarr array.

    Parameters
    ----------
    spec : path-like
        ``STACK.tif``, a folder of 2-D TIFF slices (sorted by name), ``scan.h5`` /
        ``scan.h5:/exchange/data`` or ``scan.zarr`` / ``scan.zarr:path`` (see
        :func:`parse_volume_path`). Without an internal path an HDF5 file gives
        ``/exchange/data`` (DXchange) or its only 3-D dataset, a Zarr group its OME-Zarr
        level 0 or its only 3-D array.

    Returns
    -------
    Stack
        ``data`` is a :class:`LazyVolume` for HDF5 / Zarr (z slabs are read on indexing), a
        memmap for plain TIFF stacks, an in-memory array for TIFF folders. ``voxel_size`` is
        ``(dz, dy, dx)`` where the file states it (HDF5: dataset attributes ``voxel_size`` /
        ``element_size_um`` / ``pixel_size``, else DXchange
        ``/measurement/instrument/detector/pixel_size``; OME-Zarr: the level's
        ``coordinateTransformations`` scale; plain Zarr: array attributes), else None;
        ``metadata["units"]`` the unit when stated.

    Raises
    ------
    InputError
        Missing file, unreadable container, missing or ambiguous dataset, not 3-D.
    """
    src = parse_volume_path(spec)
    if src.kind == "tiff":
        return read_stack(src.path)
    if src.kind == "tiff_folder":
        return _read_tiff_folder(src.path)
    ds, key, container = _open_dataset(src)
    label = f"{src.path}:{key}"
    lead = _check_shape(label, ds.shape, ds.dtype)
    if src.kind == "hdf5":
        vs, unit = _attr_voxel_size(ds.attrs)
        if vs is None:
            vs, unit = _dxchange_voxel_size(container)
        container.close()
    else:
        vs, unit = _ome_voxel_size(container, key)
        if vs is None:
            vs, unit = _attr_voxel_size(dict(ds.attrs))
    resolved = VolumePath(src.path, src.kind, key)
    data = LazyVolume(resolved, ds.shape[lead:], ds.dtype, lead)
    meta = {"units": unit, "source": {"kind": src.kind, "path": str(src.path), "dataset": key}}
    return Stack(data, vs, meta)


def _read_tiff_folder(path: Path) -> Stack:
    import tifffile

    files = sorted(p for p in path.iterdir() if p.suffix.lower() in TIFF_SUFFIXES)
    if not files:
        raise InputError(f"{path}: folder holds no .tif/.tiff slices")
    try:
        seq = tifffile.TiffSequence([str(f) for f in files], pattern=None)
        data = seq.asarray()
    except Exception as exc:  # noqa: BLE001 - any reader failure is bad input
        raise InputError(f"{path}: cannot read the TIFF slices ({exc})") from None
    data = np.squeeze(data)
    if data.ndim != 3:
        raise InputError(f"{path}: slices do not form a 3-D stack (shape {data.shape})")
    return Stack(data, None, {"units": None, "source": {"kind": "tiff_folder",
                                                        "path": str(path)}})
