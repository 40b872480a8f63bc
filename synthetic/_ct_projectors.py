"""Slice projectors of the scanner mode (:mod:`synthetic.scanner`): parallel beam on
astra-toolbox's CPU ``linear`` projector or scikit-image's ``radon``/``iradon``, fan beam on
astra's ``line_fanflat`` projector rebinned to parallel rays for the (parallel-only) CPU FBP.

Lengths in voxels; a detector pixel is one voxel wide at the rotation axis; the rotation
axis is the slice centre.
"""

from __future__ import annotations

import math

import numpy as np

_ASTRA_FILTER = {"ramp": "ram-lak", "shepp-logan": "shepp-logan", "hann": "hann"}


def astra_available() -> bool:
    """True when astra-toolbox imports (the fast CPU projector)."""
    try:
        import astra  # noqa: F401
    except (ImportError, OSError):  # pragma: no cover - depends on the installation
        return False
    return True


def reconstruction_circle(ny: int, nx: int) -> np.ndarray:
    """Boolean ``(ny, nx)`` mask of the voxels inside the reconstruction circle.

    The circle is centred on the rotation axis (the slice centre) with radius
    ``(max(ny, nx) - 1) / 2`` voxels: the voxel centres that every projection covers.
    """
    r = (max(ny, nx) - 1) / 2.0
    y = np.arange(ny) - (ny - 1) / 2.0
    x = np.arange(nx) - (nx - 1) / 2.0
    return (y[:, None] ** 2 + x[None, :] ** 2) <= r * r + 1e-9


class _Parallel:
    """Parallel-beam projector + FBP on one (ny, nx) slice (astra-toolbox or skimage)."""

    def __init__(self, ny, nx, n_angles, filt, backend):
        self.ny, self.nx = ny, nx
        self.n_det = max(ny, nx)
        self.angles = np.linspace(0.0, np.pi, int(n_angles), endpoint=False)
        self.backend = backend
        self.filt = filt
        if backend == "astra":
            import astra
            self._astra = astra
            vg = astra.create_vol_geom(ny, nx)
            pg = astra.create_proj_geom("parallel", 1.0, self.n_det, self.angles)
            self._pid = astra.create_projector("linear", pg, vg)
            self._vol = astra.data2d.create("-vol", vg, 0.0)
            self._sino = astra.data2d.create("-sino", pg, 0.0)
            self._rec = astra.data2d.create("-vol", vg, 0.0)
            cfg = astra.astra_dict("FP")
            cfg.update(ProjectorId=self._pid, ProjectionDataId=self._sino,
                       VolumeDataId=self._vol)
            self._fp = astra.algorithm.create(cfg)
            cfg = astra.astra_dict("FBP")
            cfg.update(ProjectorId=self._pid, ProjectionDataId=self._sino,
                       ReconstructionDataId=self._rec, FilterType=_ASTRA_FILTER[filt])
            self._fbp = astra.algorithm.create(cfg)
        else:
            from skimage.transform import iradon, radon
            self._radon, self._iradon = radon, iradon
            self._deg = np.degrees(self.angles)

    def _square(self, img):
        n = self.n_det
        out = np.zeros((n, n), np.float64)
        oy, ox = (n - self.ny) // 2, (n - self.nx) // 2
        out[oy:oy + self.ny, ox:ox + self.nx] = img
        return out, oy, ox

    def project(self, img) -> np.ndarray:
        """Line integrals (voxels x attenuation) of a slice: ``(n_angles, n_det)``."""
        if self.backend == "astra":
            self._astra.data2d.store(self._vol, np.ascontiguousarray(img, dtype=np.float32))
            self._astra.algorithm.run(self._fp)
            return self._astra.data2d.get(self._sino).astype(np.float64)
        sq, _, _ = self._square(img)
        s = self._radon(sq, self._deg, circle=False)  # (L, n_angles), L >= n_det
        a = (s.shape[0] - self.n_det) // 2
        return np.ascontiguousarray(s[a:a + self.n_det].T)

    def reconstruct(self, sino) -> np.ndarray:
        """Filtered back projection of ``(n_angles, n_det)`` line integrals: ``(ny, nx)``."""
        if self.backend == "astra":
            self._astra.data2d.store(self._sino, np.ascontiguousarray(sino, dtype=np.float32))
            self._astra.algorithm.run(self._fbp)
            return self._astra.data2d.get(self._rec).astype(np.float32)
        rec = self._iradon(np.ascontiguousarray(np.asarray(sino, np.float64).T), self._deg,
                           filter_name=self.filt, circle=True, output_size=self.n_det)
        oy, ox = (self.n_det - self.ny) // 2, (self.n_det - self.nx) // 2
        return rec[oy:oy + self.ny, ox:ox + self.nx].astype(np.float32)

    def close(self):
        if self.backend == "astra":
            a = self._astra
            a.algorithm.delete([self._fp, self._fbp])
            a.data2d.delete([self._vol, self._sino, self._rec])
            a.projector.delete(self._pid)
            self.backend = None


class _Fan:
    """Flat-detector fan beam over 360 deg (astra ``line_fanflat``), rebinned to parallel
    rays for the FBP (astra's CPU FBP is parallel-beam only)."""

    def __init__(self, ny, nx, n_angles, filt, source_distance, detector_distance):
        import astra
        from scipy import ndimage
        self._astra, self._ndimage = astra, ndimage
        self.parallel = _Parallel(ny, nx, n_angles // 2, filt, "astra")
        n = self.parallel.n_det
        dso = float(source_distance) * n
        dod = float(detector_distance) * n
        self.magnification = (dso + dod) / dso
        r = n / 2.0 + 1.0
        umax = (dso + dod) * r / math.sqrt(dso * dso - r * r)
        self.n_det = 2 * int(math.ceil(umax / self.magnification)) + 4
        self.angles = np.linspace(0.0, 2 * np.pi, int(n_angles), endpoint=False)
        vg = astra.create_vol_geom(ny, nx)
        pg = astra.create_proj_geom("fanflat", self.magnification, self.n_det, self.angles,
                                    dso, dod)
        self._pid = astra.create_projector("line_fanflat", pg, vg)
        self._vol = astra.data2d.create("-vol", vg, 0.0)
        self._sino = astra.data2d.create("-sino", pg, 0.0)
        cfg = astra.astra_dict("FP")
        cfg.update(ProjectorId=self._pid, ProjectionDataId=self._sino, VolumeDataId=self._vol)
        self._fp = astra.algorithm.create(cfg)
        # parallel ray (theta, t) = fan ray at source angle beta = theta + gamma hitting the
        # detector at u = (dso + dod) tan(gamma), gamma = asin(t / dso) (astra's conventions,
        # checked against its parallel projector in the tests)
        t = np.arange(n) - (n - 1) / 2.0
        gam = np.arcsin(t / dso)
        beta = self.parallel.angles[:, None] + gam[None, :]
        u = np.broadcast_to((dso + dod) * np.tan(gam)[None, :], beta.shape)
        self._coords = np.stack([np.mod(beta, 2 * np.pi) / (2 * np.pi) * len(self.angles),
                                 u / self.magnification + (self.n_det - 1) / 2.0])
        self.info = {"source_axis": dso, "axis_detector": dod,
                     "magnification": self.magnification, "n_det_fan": self.n_det,
                     "fan_angle_deg": float(2 * np.degrees(np.arctan(
                         (self.n_det / 2.0) * self.magnification / (dso + dod))))}

    def project(self, img) -> np.ndarray:
        self._astra.data2d.store(self._vol, np.ascontiguousarray(img, dtype=np.float32))
        self._astra.algorithm.run(self._fp)
        return self._astra.data2d.get(self._sino).astype(np.float64)

    def rebin(self, fan_sino) -> np.ndarray:
        """Fan-beam ``(n_angles, n_det_fan)`` -> parallel ``(n_angles / 2, n_det)``."""
        # wrap in angle; the detector axis is never left (the fan covers the circle)
        ext = np.concatenate([fan_sino, fan_sino[:1]], axis=0)
        return self._ndimage.map_coordinates(ext, self._coords, order=1, mode="nearest")

    def reconstruct(self, fan_sino) -> np.ndarray:
        return self.parallel.reconstruct(self.rebin(fan_sino))

    def close(self):
        a = self._astra
        a.algorithm.delete(self._fp)
        a.data2d.delete([self._vol, self._sino])
        a.projector.delete(self._pid)
        self.parallel.close()
