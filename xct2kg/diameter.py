"""The bead diameter from the data: radius column, contact peak of g(r), minimum pair distance.

Every volume statistic is in units of the bead volume, so the diameter sets phi and k
(``dk/dln d`` is about -36 k: a 1 % error in d moves k by a third). :func:`choose_diameter`
picks it in this order and names the choice (``diameter_source``):

1. ``argument``: the user's ``--diameter``;
2. ``sidecar``: the nominal diameter recorded with the packing (simulations);
3. ``radius_column`` -- when the radii vary (a measured table, a polydisperse packing):
   ``d = 2 <r>``, with the spread reported as the coefficient of variation ``cv``;
4. ``min_pair_distance`` -- only for monodisperse tables (all radii equal, as simulations
   write them) and only when it agrees within 1 % with the contact peak of ``g(r)``
   (:func:`contact_peak`); otherwise ``d = 2 r`` (``radius_column``);
5. ``gr_contact_peak`` -- a table with no size column at all.

The other estimates are computed as well (``candidates``) and a warning is returned for
each one that differs from the chosen diameter by more than :data:`AGREEMENT` (1 %): a
minimum pair distance well below the radius-column diameter means overlapping pairs
(measurement error), not small beads.
"""

from __future__ import annotations

import numpy as np

from .packing import Packing

__all__ = ["AGREEMENT", "choose_diameter", "contact_peak"]

#: Relative disagreement between diameter estimates above which a warning is issued.
AGREEMENT = 0.01
#: Radii with a relative spread below this count as monodisperse.
MONODISPERSE_CV = 1e-6


def _tree(packing: Packing):
    from scipy.spatial import cKDTree

    pos = np.asarray(packing.positions, dtype=np.float64)
    if packing.periodic:
        L = np.asarray(packing.domain.lengths)
        w = np.mod(pos, L)
        w = np.where(w >= L, w - L, w)
        return cKDTree(w, boxsize=L), w
    return cKDTree(pos), pos


def contact_peak(packing: Packing, *, bin_frac: float = 0.002) -> float:
    """Location of the contact peak of the pair distribution ``g(r)`` (packing units).

    Pair distances up to 1.3 times the median nearest-neighbour distance ``s``, histogram
    with bins of ``bin_frac * s`` weighted by ``1/r^2`` (the shell area of ``g(r)``),
    smoothed with a 3-bin Gaussian; the peak is the highest bin, refined by a parabola
    through it and its neighbours. Wall beads take no part.

    Returns
    -------
    float
        ``nan`` for fewer than 10 pairs.
    """
    keep = ~np.asarray(packing.wall, bool)
    if keep.sum() < 3:
        return float("nan")
    sub = packing if keep.all() else packing.replace(
        positions=packing.positions[keep], radii=packing.radii[keep], wall=None,
        extras={})
    tree, pos = _tree(sub)
    dist, _ = tree.query(pos, k=2)
    s = float(np.median(dist[:, 1]))
    if not s > 0:
        return float("nan")
    pairs = tree.query_pairs(1.3 * s, output_type="ndarray")
    if len(pairs) < 10:
        return float("nan")
    delta = pos[pairs[:, 0]] - pos[pairs[:, 1]]
    if sub.periodic:
        L = np.asarray(sub.domain.lengths)
        delta -= L * np.round(delta / L)
    r = np.sqrt(np.einsum("ij,ij->i", delta, delta))
    width = bin_frac * s
    edges = np.arange(0.7 * s, 1.3 * s + width, width)
    hist, _ = np.histogram(r, bins=edges, weights=1.0 / np.maximum(r, 1e-300) ** 2)
    kern = np.exp(-0.5 * (np.arange(-9, 10) / 3.0) ** 2)
    smooth = np.convolve(hist, kern / kern.sum(), mode="same")
    i = int(np.argmax(smooth))
    centres = 0.5 * (edges[1:] + edges[:-1])
    if 0 < i < smooth.size - 1:
        a, b, c = smooth[i - 1], smooth[i], smooth[i + 1]
        den = a - 2 * b + c
        shift = 0.5 * (a - c) / den if den < 0 else 0.0
        return float(centres[i] + np.clip(shift, -0.5, 0.5) * width)
    return float(centres[i])


def choose_diameter(packing: Packing, diameter: float | None = None) -> dict:
    """Pick the bead diameter (rules in the module docstring) and say why.

    Parameters
    ----------
    packing : Packing
        ``metadata["radius_column"] = False`` marks a table without sizes (radii 0).
    diameter : float, optional
        The user's diameter (packing units); wins over everything.

    Returns
    -------
    dict
        ``diameter`` (packing units), ``source``, ``radius_cv`` (std/mean of the non-wall
        radii, None without radii), ``candidates`` (``radius_column``,
        ``min_pair_distance``, ``gr_contact_peak``, ``sidecar``: each a diameter or None),
        ``warnings`` (list of str).
    """
    loose = ~np.asarray(packing.wall, bool)
    radii = np.asarray(packing.radii)[loose]
    has_radii = packing.metadata.get("radius_column", True) is not False and \
        radii.size > 0 and float(radii.mean()) > 0
    cv = float(radii.std() / radii.mean()) if has_radii else None
    mpd_all = packing.replace(positions=packing.positions[loose], radii=radii, wall=None,
                              extras={}) if not loose.all() else packing
    cand = {
        "radius_column": 2.0 * float(radii.mean()) if has_radii else None,
        "min_pair_distance": float(mpd_all.min_pair_distance()),
        "gr_contact_peak": contact_peak(packing),
        "sidecar": packing.diameter,
    }
    peak, mpd = cand["gr_contact_peak"], cand["min_pair_distance"]
    warnings = []
    if diameter is not None:
        d, source = float(diameter), "argument"
    elif packing.diameter is not None:
        d, source = float(packing.diameter), "sidecar"
    elif has_radii and cv > MONODISPERSE_CV:
        d, source = cand["radius_column"], "radius_column"
    elif has_radii:
        if np.isfinite(peak) and abs(mpd - peak) <= AGREEMENT * peak:
            d, source = mpd, "min_pair_distance"
        else:
            d, source = cand["radius_column"], "radius_column"
    else:
        d, source = peak, "gr_contact_peak"
        warnings.append(f"the table has no radius column: d = {peak:.6g} {packing.units} "
                        "from the contact peak of g(r); pass --diameter if you know it, or "
                        "map a size column with --columns")
    if not (np.isfinite(d) and d > 0):
        from .errors import InputError

        raise InputError("cannot determine the bead diameter from the table; pass --diameter")
    labels = {"radius_column": "2 x mean radius", "min_pair_distance":
              "the minimum pair distance", "gr_contact_peak": "the contact peak of g(r)"}
    for key, label in labels.items():
        v = cand[key]
        if key == source or v is None or not np.isfinite(v):
            continue
        rel = v / d - 1.0
        if abs(rel) > AGREEMENT:
            why = (" (overlapping pairs: centre or radius errors of a measurement, or soft "
                   "contacts of a simulation)" if key == "min_pair_distance" and rel < 0 else "")
            warnings.append(f"{label} is {v:.6g} {packing.units}, {rel:+.1%} from the chosen "
                            f"diameter {d:.6g} ({source}){why}")
    return {"diameter": float(d), "source": source, "radius_cv": cv, "candidates": cand,
            "warnings": warnings}
