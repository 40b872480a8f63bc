"""Geometry of a poured packing (:mod:`synthetic.dem`): overlaps, interior region and phi.

Lengths in the packing's units (metres for a pour) unless said otherwise; overlaps are
reported in units of the bead diameter. The public names are re-exported by
:mod:`synthetic.dem`.
"""

from __future__ import annotations

import math

import numpy as np

from xct2kg.errors import InputError
from xct2kg.packing import Cylinder, Packing


# ------------------------------------------------------------------------ overlaps

def max_overlap(positions: np.ndarray, diameter: float, wall: np.ndarray | None = None,
                backstop_radius: float | None = None) -> tuple[float, float, int]:
    """Largest bead-bead (and bead-backstop) overlap, in units of ``diameter``.

    Parameters
    ----------
    positions : (N, 3) array
        Bead centres (any length unit; ``diameter`` in the same unit).
    diameter : float
        Bead diameter.
    wall : (N,) bool, optional
        Frozen beads; wall-wall pairs are ignored (they never interact).
    backstop_radius : float, optional
        Radius of the smooth cylinder about the z axis (and the floor plane z = 0) that loose
        beads also touch.

    Returns
    -------
    max_overlap : float
        Largest ``(d - distance) / d`` over contacts (0 if none).
    mean_overlap : float
        Mean overlap over contacts, in d.
    n_contacts : int
        Number of bead-bead contacts.
    """
    from scipy.spatial import cKDTree

    pos = np.asarray(positions, dtype=np.float64)
    wall = np.zeros(len(pos), bool) if wall is None else np.asarray(wall, bool)
    pairs = cKDTree(pos).query_pairs(diameter, output_type="ndarray")
    if len(pairs):
        pairs = pairs[~(wall[pairs[:, 0]] & wall[pairs[:, 1]])]
    dist = (np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1) if len(pairs)
            else np.zeros(0))
    ov = (diameter - dist) / diameter
    extra = []
    if backstop_radius is not None:
        loose = pos[~wall]
        extra.append((np.hypot(loose[:, 0], loose[:, 1]) + 0.5 * diameter - backstop_radius)
                     / diameter)
        extra.append((0.5 * diameter - loose[:, 2]) / diameter)
    mx = max([float(ov.max()) if len(ov) else 0.0] + [float(e.max()) for e in extra if len(e)])
    return max(mx, 0.0), float(ov.mean()) if len(ov) else 0.0, int(len(ov))


# ------------------------------------------------------------------------ interior phi

def interior_region(packing: Packing, margin: float = 2.0) -> dict:
    """Interior region of a poured packing: ``margin`` d away from the rough surfaces.

    Parameters
    ----------
    packing : Packing
        From :func:`pour` (uses ``metadata["dem"]["geometry_m"]``), or any packing with a
        :class:`~xct2kg.packing.Cylinder` domain (then its radius, ``z_min`` and ``z_max``).
    margin : float
        Distance in bead diameters from the wall's inner surface, the floor layer's top and
        the free surface (top of the highest loose bead).

    Returns
    -------
    dict
        ``radius``, ``z_min``, ``z_max`` in packing units (for the paper's pour: r < 9 d,
        z > 3 d, z < top - 2 d).
    """
    d = packing.diameter or packing.min_pair_distance()
    geo = packing.metadata.get("dem", {}).get("geometry_m")
    if geo is not None:
        scale = {"m": 1.0, "mm": 1e3}.get(packing.units, None)
        if scale is None:
            raise InputError(f"DEM geometry is in metres; packing units are {packing.units!r}")
        r_in, z0, z1 = (geo["inner_radius"] * scale, geo["floor_top"] * scale,
                        geo["surface"] * scale)
    elif isinstance(packing.domain, Cylinder):
        r_in, z0, z1 = packing.domain.radius, packing.domain.z_min, packing.domain.z_max
    else:
        raise InputError("interior_region needs a cylinder packing")
    region = {"radius": r_in - margin * d, "z_min": z0 + margin * d, "z_max": z1 - margin * d,
              "margin_d": float(margin)}
    if region["radius"] <= 0 or region["z_max"] <= region["z_min"]:
        raise InputError(f"the packing has no interior {margin:g} d away from its boundary")
    return region


def _unit_ball_points(m: int = 20) -> np.ndarray:
    h = 2.0 / m
    g = -1.0 + h * (np.arange(m) + 0.5)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    P = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    return P[np.einsum("ij,ij->i", P, P) <= 1.0]


def interior_phi(packing: Packing, margin: float = 2.0, region: dict | None = None) -> float:
    """Solid volume fraction of the interior cylinder region (spheres cut by its surface).

    Beads wholly inside count ``pi d^3/6``; beads cut by the region's surface count the
    fraction of a fixed midpoint grid of 4,224 points in the ball that lies inside (error per
    cut bead below 1e-2 of its volume, so below 1e-3 in phi for the paper's pour).

    Parameters
    ----------
    packing : Packing
    margin : float
        See :func:`interior_region` (ignored when ``region`` is given).
    region : dict, optional
        ``radius``, ``z_min``, ``z_max`` in packing units.

    Returns
    -------
    float
    """
    reg = region or interior_region(packing, margin)
    R, z0, z1 = reg["radius"], reg["z_min"], reg["z_max"]
    pos, rad = packing.positions, packing.radii
    rho = np.hypot(pos[:, 0], pos[:, 1])
    inside = (rho + rad <= R) & (pos[:, 2] - rad >= z0) & (pos[:, 2] + rad <= z1)
    outside = (rho - rad >= R) | (pos[:, 2] + rad <= z0) | (pos[:, 2] - rad >= z1)
    cut = ~inside & ~outside
    vol = float(np.sum(4.0 / 3.0 * math.pi * rad[inside] ** 3))
    if cut.any():
        P = _unit_ball_points()
        for c, rr in zip(pos[cut], rad[cut]):
            q = c + rr * P
            f = np.mean((np.hypot(q[:, 0], q[:, 1]) < R) & (q[:, 2] > z0) & (q[:, 2] < z1))
            vol += f * 4.0 / 3.0 * math.pi * rr**3
    return float(vol / (math.pi * R**2 * (z1 - z0)))
