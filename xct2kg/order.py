"""Local bond-orientational order: Steinhardt q_l per bead and crystal-like beads.

For bead ``i`` with neighbours ``j in N(i)`` (centres closer than ``cutoff``), the complex
vector ``q_lm(i) = <Y_lm(r_ij)>_j`` (``m = -l..l``) gives the Steinhardt order

    q_l(i) = sqrt(4 pi / (2l + 1) sum_m |q_lm(i)|^2)

(fcc 0.5745, hcp 0.4848 for l = 6 with the 12 nearest neighbours; a dense liquid or a
random packing about 0.3-0.45). Two neighbours are *bonded* (ten Wolde, Ruiz-Montero &
Frenkel 1995; Auer & Frenkel 2004) when the normalised product

    d_l(i, j) = Re sum_m q_lm(i) q_lm(j)* / (|q_l(i)| |q_l(j)|)

exceeds ``bond_threshold`` (0.7), and a bead is *crystal-like* when it has at least
``min_bonds`` (7) such bonds. This is the measure freud's ``SolidLiquid`` computes
(``q_threshold=0.7, solid_threshold=7, normalize_q=True``).

Lengths are in the packing's units; :func:`crystallinity` takes the cutoff in bead
diameters (default 1.4 d: between the first shell at 1 d and the second at sqrt(2) d of a
close-packed crystal, near the first minimum of g(r) of a dense packing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import sph_harm_y

from .errors import InputError
from .packing import Packing, PeriodicBox

__all__ = [
    "BOND_THRESHOLD",
    "CUTOFF_D",
    "MIN_BONDS",
    "Q6_FCC",
    "Q6_HCP",
    "OrderResult",
    "bond_order",
    "crystallinity",
    "fcc_lattice",
    "hcp_lattice",
    "neighbour_bonds",
]

#: Steinhardt q6 of a perfect fcc / hcp crystal with its 12 nearest neighbours.
Q6_FCC = 0.57452
Q6_HCP = 0.48476
#: ten Wolde/Frenkel criterion: d6 > 0.7 is a solid-like bond, >= 7 such bonds a crystal-like bead.
BOND_THRESHOLD = 0.7
MIN_BONDS = 7
#: Default neighbour cutoff in bead diameters.
CUTOFF_D = 1.4


@dataclass(frozen=True)
class OrderResult:
    """Per-bead bond-orientational order (rows in the order of the input positions).

    Attributes
    ----------
    l : int
        Degree of the spherical harmonics.
    ql : (N,) ndarray
        Steinhardt ``q_l`` per bead (nan for a bead with no neighbour).
    n_neighbours : (N,) ndarray of int
    n_bonds : (N,) ndarray of int
        Neighbours ``j`` with ``d_l(i, j) > bond_threshold``.
    crystal : (N,) ndarray of bool
        ``n_bonds >= min_bonds``.
    qlm : (N, 2l+1) complex ndarray
        ``q_lm(i)``, ``m = -l..l``.
    """

    l: int
    ql: np.ndarray
    n_neighbours: np.ndarray
    n_bonds: np.ndarray
    crystal: np.ndarray
    qlm: np.ndarray

    @property
    def crystal_fraction(self) -> float:
        """Fraction of crystal-like beads."""
        return float(np.mean(self.crystal)) if len(self.crystal) else float("nan")

    @property
    def mean_ql(self) -> float:
        """Mean ``q_l`` over the beads that have neighbours."""
        return float(np.nanmean(self.ql)) if np.isfinite(self.ql).any() else float("nan")


def neighbour_bonds(positions, cutoff, box=None):
    """Directed neighbour bonds ``(i, j, r_j - r_i)`` of all pairs closer than ``cutoff``.

    Parameters
    ----------
    positions : (N, 3) array_like
        Centres (x, y, z), inside ``[0, L)`` for a periodic box.
    cutoff : float
        Neighbour distance, in the units of ``positions``.
    box : (3,) array_like or None
        Periodic box lengths (minimum-image bonds), or None for open boundaries.

    Returns
    -------
    i, j : (B,) ndarray of int
        Both directions of every pair.
    vec : (B, 3) ndarray
        Bond vectors ``r_j - r_i`` (minimum image).
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise InputError(f"positions must be (N, 3), got shape {pos.shape}")
    if not cutoff > 0:
        raise InputError(f"neighbour cutoff must be positive, got {cutoff!r}")
    if box is not None:
        L = np.asarray(box, dtype=np.float64)
        if 2 * cutoff >= L.min():
            raise InputError(f"cutoff {cutoff} is more than half the periodic box {L.min()}")
        pos = np.mod(pos, L)
        pos[pos >= L] = 0.0
        tree = cKDTree(pos, boxsize=L)
    else:
        tree = cKDTree(pos)
    pairs = tree.query_pairs(cutoff, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    vec = pos[j] - pos[i]
    if box is not None:
        vec -= L * np.round(vec / L)
    return i, j, vec


def bond_order(positions, cutoff, box=None, *, l=6, bond_threshold=BOND_THRESHOLD,
               min_bonds=MIN_BONDS) -> OrderResult:
    """Steinhardt ``q_l`` and the crystal-like-bead criterion for every bead.

    Parameters
    ----------
    positions : (N, 3) array_like
        Centres (x, y, z).
    cutoff : float
        Neighbour distance in the units of ``positions``.
    box : (3,) array_like or None
        Periodic box lengths, or None (open boundaries: beads near the edge have fewer
        neighbours and fewer bonds).
    l : int
        Degree (6 for close-packed crystals).
    bond_threshold : float
        ``d_l(i, j)`` above which a neighbour pair is a solid-like bond.
    min_bonds : int
        Solid-like bonds that make a bead crystal-like.

    Returns
    -------
    OrderResult
    """
    pos = np.asarray(positions, dtype=np.float64)
    n = len(pos)
    if int(l) != l or l < 1:
        raise InputError(f"l must be a positive integer, got {l!r}")
    i, j, vec = neighbour_bonds(pos, cutoff, box)
    r = np.linalg.norm(vec, axis=1)
    theta = np.arccos(np.clip(vec[:, 2] / r, -1.0, 1.0))
    phi = np.mod(np.arctan2(vec[:, 1], vec[:, 0]), 2 * np.pi)
    m = np.arange(-l, l + 1)
    ylm = sph_harm_y(l, m[None, :], theta[:, None], phi[:, None])   # (B, 2l+1)
    nn = np.bincount(i, minlength=n)
    qlm = np.zeros((n, 2 * l + 1), dtype=np.complex128)
    np.add.at(qlm, i, ylm)
    with np.errstate(invalid="ignore", divide="ignore"):
        qlm /= nn[:, None]
        norm = np.sqrt(np.sum(np.abs(qlm) ** 2, axis=1))
        ql = np.sqrt(4 * np.pi / (2 * l + 1)) * norm
        ql[nn == 0] = np.nan
        dl = np.real(np.sum(qlm[i] * np.conj(qlm[j]), axis=1)) / (norm[i] * norm[j])
    bonds = np.bincount(i[dl > bond_threshold], minlength=n)
    return OrderResult(l=int(l), ql=ql, n_neighbours=nn, n_bonds=bonds,
                       crystal=bonds >= min_bonds, qlm=qlm)


def crystallinity(packing: Packing, cutoff_d: float = CUTOFF_D, **kwargs) -> OrderResult:
    """Bond-orientational order of a packing, neighbours within ``cutoff_d`` bead diameters.

    Periodic boxes use minimum-image bonds; other domains open boundaries. ``kwargs`` go to
    :func:`bond_order` (``l``, ``bond_threshold``, ``min_bonds``).
    """
    box = packing.domain.lengths if isinstance(packing.domain, PeriodicBox) else None
    return bond_order(packing.positions, cutoff_d * float(packing.diameter), box, **kwargs)


def fcc_lattice(cells: int, spacing: float = 1.0):
    """fcc crystal of ``4 cells^3`` sites, nearest-neighbour distance ``spacing``.

    Returns
    -------
    positions : (N, 3) ndarray
    box : (3,) ndarray
        The periodic box that the lattice fills.
    """
    a = spacing * np.sqrt(2.0)
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = (g[:, None, :] + basis[None]).reshape(-1, 3) * a
    return pos, np.full(3, cells * a)


def hcp_lattice(nx: int, ny: int, nz: int, spacing: float = 1.0):
    """hcp crystal (ABAB stacking along z) of ``4 nx ny nz`` sites, neighbour distance ``spacing``.

    Uses the orthorhombic cell ``a x sqrt(3) a x c`` with ``c = sqrt(8/3) a``.

    Returns
    -------
    positions : (N, 3) ndarray
    box : (3,) ndarray
    """
    a = float(spacing)
    cell = np.array([a, np.sqrt(3) * a, np.sqrt(8 / 3) * a])
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 1 / 6, 0.5], [0, 2 / 3, 0.5]])
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"),
                 -1).reshape(-1, 3)
    pos = ((g[:, None, :] + basis[None]) * cell).reshape(-1, 3)
    return pos, cell * np.array([nx, ny, nz])
