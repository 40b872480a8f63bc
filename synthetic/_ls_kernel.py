"""Numba kernels of the Lubachevsky-Stillinger event-driven MD (see :mod:`synthetic.ls`).

Everything here sees plain contiguous float64 / int64 arrays. Lengths are in units of the
periodic box side ``L`` (the public module uses ``L = 1``), time in units where the held
r.m.s. speed is ``v_rms``.

Scheme
------
Each sphere holds exactly one scheduled event (a collision, a neighbour-list update or a
*check*); a two-level queue orders them (blocks of 16 spheres, a 4-ary heap of the block
minima that stays in the core's cache), and while an event is processed the records of the
spheres whose events come next, and at a collision those of both lists, are prefetched (at
N = 10^5 the sphere records are out of cache, and the latency, not the arithmetic, set the
cost per collision). Index arrays are int32 (half
the memory traffic).
Scheduling follows the Skoge-Donev code: when sphere ``i`` predicts, a partner ``j`` is
accepted only if their collision comes before ``j``'s own event; the collision is then given
to both (``j``'s former partner ``k`` keeps its time but becomes a check), so collisions are
always symmetric. After a collision ``i`` re-predicts at once and ``j`` gets a check at the
same time, which re-predicts it next. A sphere re-predicts after every change of its
trajectory, and a pair's collision is missed only if one of the two has an earlier event, at
which it re-predicts. Events per cycle are counted as in that code (the collision and the
partner's check are two events), which matters for the jamming densities at fast growth.

Collisions are predicted only against a per-sphere neighbour list (the bounding
neighbourhoods of Donev, Torquato & Stillinger, J. Comput. Phys. 202, 2005): at its last
list update sphere ``i`` got a ball of radius ``R_i = r_i (1 + skin)`` centred on it, and
its list holds every ``j`` whose ball overlaps that ball; two spheres that stay inside their
balls can touch only if the balls overlap. When ``i`` would leave its ball (it moves, and its
radius grows, so the skin shrinks) it gets a *list update* event: a new ball and a new list
from the cell grid, which holds the ball centres (cell side ``w >= 2 max R``), and ``i`` is
added to / removed from the lists of the others (lists are symmetric). Near jamming a list
holds the ~12-15 touching neighbours instead of the ~35 spheres of 27 cells, and list
updates are rare. The relative skin is set at each cycle start from the packing fraction
(:func:`_skin`: large when dilute, where spheres fly far between collisions and lists are
short anyway). List updates count as one event each (the transfers of the cell scheme).

Radii grow in proportion to themselves, ``r_i(t) = r_i (1 + kg t)`` (``kg = gr_i / r_i``, the
same for all spheres), with ``t`` measured from the start of the cycle (all spheres are
synchronised there). When the largest radius reaches ``w / (2 (1 + skin / 2))`` the grid of
ball centres is rebuilt in place with fewer cells: balls, lists and the calendar stay valid,
so nothing is re-predicted (the Skoge-Donev code synchronises and re-predicts all spheres
there: at N = 10^5 those set-up predictions were a third of all in the dilute phase). At
the start of each cycle the sphere records are copied in cell (Morton) order into one
64-byte row each, for memory locality, and copied back at its end.

Collision rule for growing spheres: with ``u`` the separating normal speed and
``a = gr_i + gr_j`` the growth speed of the contact distance, the pair leaves with
``u' = 2a - u`` -- the elastic reflection in the frame of the growing surfaces, so that
``u' - a = a - u > 0``: the pair separates at least at the growth speed. This is the rule of
the original (2006) Skoge-Donev code, whose jamming densities the tests reproduce; the 2009
polydisperse revision of that code adds ``4a`` instead, which heats fast runs and jams them
denser (N = 1000, G = 0.5: 0.572 instead of 0.535). At ``a = 0`` it is the elastic collision
of equal unit masses.

The reduced pressure of a cycle is ``p = 1 + sum(sigma J) / (3 N kT dt)`` with ``J`` the
impulse of each collision, ``sigma`` the contact distance and ``kT`` the mean of the kinetic
temperature at the start and end of the cycle (unit masses).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

INF = np.inf

# run() status codes (stop reasons); keep in sync with synthetic.ls.STOP_REASONS
ST_CHUNK = 0        # ran the requested number of cycles
ST_PRESSURE = 1     # reduced pressure reached the target
ST_PHI = 2          # packing fraction reached the target (exactly, mid-cycle)
ST_EVENTS = 3       # event budget spent
ST_COLLISIONS = 4   # collision budget spent
ST_BOX = 5          # the largest sphere reached the box side: cannot grow further

# counters layout (int64 array)
# (C_TRANSFER counts neighbour-list updates; the name is kept from the cell-transfer scheme,
# the layout is that of the checkpoints)
C_EVENTS, C_COLL, C_TRANSFER, C_CHECK, C_CYCLES, C_REBUILD = 0, 1, 2, 3, 4, 5
N_COUNTERS = 6

# per-cycle log columns (float64)
L_PHI, L_P, L_DT, L_VIRIAL, L_KT, L_NCOLL, L_TIME = 0, 1, 2, 3, 4, 5, 6
N_LOG = 7


# ----------------------------------------------------------------------------- prefetch
@intrinsic
def _prefetch(typingctx, arr, i):
    """Hint the CPU to fetch the cache line of ``arr[i]`` (1-D) or ``arr[i, 0]`` (2-D)."""
    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        idx = [context.cast(builder, args[1], sig.args[1], types.intp)]
        idx += [context.get_constant(types.intp, 0)] * (aryty.ndim - 1)
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, idx)
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()
    return types.void(arr, i), codegen


# ----------------------------------------------------------------------------- event queue
# Two levels: the spheres (in the cell order of the segment) are grouped in blocks of QB
# consecutive indices; ``barg[b]`` is the sphere with the earliest event of block ``b`` and
# ``bkey[b]`` its time, and a 4-ary min-heap orders the N / QB blocks by ``bkey``. Its
# (key, block) pairs are interleaved at hkey[2 (k + 3)], hkey[2 (k + 3) + 1] (the index stored
# as a float, exact below 2^53); the offset of 3 slots puts the four children 4k+1 .. 4k+4 of
# a slot in one aligned 64-byte block; ``hpos`` is the slot of each block. The heap is QB
# times smaller than a heap of spheres, so it stays in the core's cache up to N ~ 10^6 (the
# deep levels of a heap of spheres are L3 misses at N = 10^5; a sift is a chain of them),
# and a new event that is not the earliest of its block costs no heap operation at all; a
# block minimum is rescanned over QB contiguous times (two cache lines). Measured from a
# p = 10^3 state at N = 10^5 (CPU time, loaded machine): 4.2-5.0 -> 3.7-4.2 us per
# collision against the 4-ary heap of spheres; no change at N = 10^4.
QSHIFT = 4
QB = 1 << QSHIFT


@njit(cache=True, error_model="numpy")
def _sift_up(hkey, hpos, key, k):
    i = int(hkey[2 * k + 7])
    ti = key[i]
    while k > 0:
        parent = (k - 1) >> 2
        pk = hkey[2 * parent + 6]
        if pk <= ti:
            break
        j = hkey[2 * parent + 7]
        hkey[2 * k + 6] = pk
        hkey[2 * k + 7] = j
        hpos[int(j)] = k
        k = parent
    hkey[2 * k + 6] = ti
    hkey[2 * k + 7] = i
    hpos[i] = k


@njit(cache=True, error_model="numpy")
def _sift_down(hkey, hpos, key, k):
    n = hpos.shape[0]
    i = int(hkey[2 * k + 7])
    ti = key[i]
    while True:
        c = 4 * k + 1
        if c >= n:
            break
        m = c
        km = hkey[2 * c + 6]
        e = c + 4 if c + 4 <= n else n
        for q in range(c + 1, e):
            kq = hkey[2 * q + 6]
            if kq < km:
                km = kq
                m = q
        if km >= ti:
            break
        j = hkey[2 * m + 7]
        hkey[2 * k + 6] = km
        hkey[2 * k + 7] = j
        hpos[int(j)] = k
        k = m
    hkey[2 * k + 6] = ti
    hkey[2 * k + 7] = i
    hpos[i] = k


@njit(cache=True, inline="always", error_model="numpy")
def _block_argmin(ev_t, b):
    lo = b << QSHIFT
    hi = lo + QB
    if hi > ev_t.shape[0]:
        hi = ev_t.shape[0]
    m = lo
    tm = ev_t[lo]
    for q in range(lo + 1, hi):
        if ev_t[q] < tm:
            tm = ev_t[q]
            m = q
    return m


@njit(cache=True, error_model="numpy")
def _q_set(i, ev_t, barg, bkey, hkey, hpos):
    """``ev_t[i]`` has changed: restore the minimum of ``i``'s block and the block's slot."""
    b = i >> QSHIFT
    t = ev_t[i]
    if t < bkey[b]:
        barg[b] = i
        bkey[b] = t
        _sift_up(hkey, hpos, bkey, hpos[b])
    elif barg[b] == i:
        m = _block_argmin(ev_t, b)
        barg[b] = m
        if ev_t[m] != bkey[b]:      # later than before (i was the minimum)
            bkey[b] = ev_t[m]
            _sift_down(hkey, hpos, bkey, hpos[b])


@njit(cache=True, error_model="numpy")
def _q_init(ev_t, barg, bkey, hkey, hpos):
    """Build the queue from ``ev_t``; the earliest sphere is then ``barg[int(hkey[7])]``."""
    nb = hpos.shape[0]
    for b in range(nb):
        m = _block_argmin(ev_t, b)
        barg[b] = m
        bkey[b] = ev_t[m]
        hkey[2 * b + 6] = bkey[b]
        hkey[2 * b + 7] = b
        hpos[b] = b
    for k in range((nb - 2) // 4, -1, -1):
        _sift_down(hkey, hpos, bkey, k)


@njit(cache=True, inline="always", error_model="numpy")
def _prefetch_next(P, Bd, nb, ev_t, ev_p, barg, hkey, nblk):
    """Start fetching the records of the spheres whose events come next.

    They are among the earliest spheres of the root's 4 child blocks (and their partners,
    whose checks follow a collision). At N = 10^5 the records (~250 bytes per sphere) are
    in L3, ~170 ns per dependent miss on the 2-core machine; the event loop is one long
    chain of such misses without this (same process, from a p = 10^3 state at N = 10^5:
    2.26 -> 1.84 us per collision; N = 10^4: 1.41 -> 1.34 us). Prefetching the
    next 16 blocks too was slower on an idle machine (2.0 us).
    """
    for q in range(1, 5 if nblk > 4 else nblk):
        c = barg[int(hkey[2 * q + 7])]
        _prefetch(P, c)
        _prefetch(nb, c)
        _prefetch(Bd, c)
        _prefetch(ev_t, c & -QB)
        c = ev_p[c]
        if c >= 0:
            _prefetch(P, c)
            _prefetch(nb, c)
            _prefetch(Bd, c)
            _prefetch(ev_t, c & -QB)


@njit(cache=True, inline="always", error_model="numpy")
def _prefetch_list(P, ev_t, nb, nbn, i):
    """Start fetching the records (and event times) of the spheres on ``i``'s list.

    Called for both spheres of a collision before it is processed: ``i`` re-predicts at
    once and its partner's check is the next event, and each prediction reads the ~12-15
    records of a list (at N = 10^5, ~17 MB of records, they come from memory: a dependent
    load over 16-32 MB costs 90-160 ns here against 40 ns within 8 MB). Same process, from
    p = 10^3 states, six runs each (median us per collision, N = 10^4 / 3 10^4 / 10^5):
    without 1.33 / 1.51 / 1.82, with 1.33 / 1.52 / 1.52; the partner's list alone 1.65 at
    10^5. Prefetching the lists of the next block minima as well, or madvise'd huge pages
    for the work arrays, gave nothing on top (1.58-1.75 at 10^5).
    """
    for m in range(nbn[i]):
        j = nb[i, m] >> 5
        _prefetch(P, j)
        _prefetch(ev_t, j)


# ----------------------------------------------------------------------------- cells
@njit(cache=True, error_model="numpy")
def _build_cells(pos, nc, w, cellc, head, nxt, prv):
    n = pos.shape[0]
    head[:] = -1
    for i in range(n):
        c = 0
        for a in range(3):
            ci = int(pos[i, a] / w)
            if ci < 0:
                ci = 0
            elif ci >= nc:
                ci = nc - 1
            cellc[i, a] = ci
        c = (cellc[i, 2] * nc + cellc[i, 1]) * nc + cellc[i, 0]
        nxt[i] = head[c]
        prv[i] = -1
        if head[c] >= 0:
            prv[head[c]] = i
        head[c] = i


@njit(cache=True, inline="always", error_model="numpy")
def _cell_remove(i, c, head, nxt, prv):
    p = prv[i]
    q = nxt[i]
    if p >= 0:
        nxt[p] = q
    else:
        head[c] = q
    if q >= 0:
        prv[q] = p


@njit(cache=True, inline="always", error_model="numpy")
def _cell_insert(i, c, head, nxt, prv):
    q = head[c]
    nxt[i] = q
    prv[i] = -1
    if q >= 0:
        prv[q] = i
    head[c] = i


# ----------------------------------------------------------------------------- prediction
@njit(cache=True, inline="always", error_model="numpy")
def _pair_time(dx, dy, dz, dvx, dvy, dvz, sig, a, dtmax):
    """Earliest ``dt >= 0`` with ``|dr + dv dt| = sig + a dt``; ``inf`` if none or if it is
    certainly not before ``dtmax`` (then no square root is taken)."""
    B = dx * dvx + dy * dvy + dz * dvz - sig * a
    A = dvx * dvx + dvy * dvy + dvz * dvz - a * a
    if B >= 0.0 and A >= 0.0:
        return INF
    C = dx * dx + dy * dy + dz * dz - sig * sig
    if B < 0.0:
        if C <= 0.0:
            return 0.0          # touching (round-off) and approaching: collide now
        # for A >= 0 the root C / (-B + sqrt(B^2 - AC)) is at least C / (-2B)
        if A >= 0.0 and C >= -2.0 * B * dtmax:
            return INF
        disc = B * B - A * C
        if disc < 0.0:
            return INF
        return C / (-B + np.sqrt(disc))
    # B >= 0 (separating faster than growing), A < 0: growth catches up later, at a root of
    # at least 2B / (-A)
    if 2.0 * B >= -A * dtmax:
        return INF
    disc = B * B - A * C
    if disc < 0.0:
        disc = 0.0
    return (B + np.sqrt(disc)) / (-A)


# Per-sphere record of the event loop, one 64-byte row per sphere (cache locality):
P_X, P_Y, P_Z, P_VX, P_VY, P_VZ, P_TL, P_R = 0, 1, 2, 3, 4, 5, 6, 7
N_P = 8


# ----------------------------------------------------------------------------- neighbour lists
# Bounding neighbourhoods (Donev, Torquato & Stillinger 2005): sphere i stays inside a ball
# ``B_i`` (centre, radius R_i) until its next *neighbour-list update*; its list holds every j
# whose ball overlaps B_i (only those can touch i), each entry ``32 j + s`` with ``s`` the
# periodic image code (``SHIFT[s]``, in box sides). Lists are symmetric. The cell grid (side
# ``w >= 2 max R``) holds the ball centres and is used only to rebuild lists.
NL_SKIN_MIN = 0.3    # relative skin near jamming (R_i = r_i (1 + skin), capped at w / 2)
NL_SKIN_MAX = 1.5
NL_FILL = 1.5        # skin from 8 phi (1 + skin)^3 = 8 NL_FILL: ~12 spheres per list
NL_CAP0 = 32         # initial list capacity (grown on demand)


@njit(cache=True, error_model="numpy")
def _skin(phi):
    """Relative skin for packing fraction ``phi``: ``(NL_FILL / phi)^(1/3) - 1``, clipped to
    [NL_SKIN_MIN, NL_SKIN_MAX] (the expected list length, ~ 8 phi (1 + skin)^3, stays ~12)."""
    s = (NL_FILL / phi) ** (1.0 / 3.0) - 1.0
    if s < NL_SKIN_MIN:
        s = NL_SKIN_MIN
    elif s > NL_SKIN_MAX:
        s = NL_SKIN_MAX
    return s


@njit(cache=True, error_model="numpy")
def _shift_table(L):
    sh = np.empty((27, 3))
    for s in range(27):
        sh[s, 0] = (s % 3 - 1) * L
        sh[s, 1] = ((s // 3) % 3 - 1) * L
        sh[s, 2] = (s // 9 - 1) * L
    return sh


@njit(cache=True, inline="always", error_model="numpy")
def _exit_time(ex, ey, ez, vx, vy, vz, c0, a):
    """Earliest ``tau >= 0`` with ``|e + v tau| = c0 - a tau`` (leaving the bounding ball);
    a lower bound when the radius grows faster than the sphere moves."""
    C = ex * ex + ey * ey + ez * ez - c0 * c0
    if c0 <= 0.0 or C >= 0.0:
        return 0.0
    vv = vx * vx + vy * vy + vz * vz
    A = vv - a * a
    B = ex * vx + ey * vy + ez * vz + c0 * a
    if A > 0.0:
        D = B * B - A * C
        if B >= 0.0:
            return -C / (B + np.sqrt(D))
        return (-B + np.sqrt(D)) / A
    return (c0 - np.sqrt(ex * ex + ey * ey + ez * ez)) / (np.sqrt(vv) + a)


@njit(cache=True, error_model="numpy")
def _nl_push(nb, nbn, i, e):
    """Append entry ``e`` to the list of ``i``; returns ``nb`` (reallocated when full)."""
    m = nb.shape[1]
    if nbn[i] >= m:
        nb2 = np.empty((nb.shape[0], 2 * m), np.int32)
        nb2[:, :m] = nb
        nb = nb2
    nb[i, nbn[i]] = e
    nbn[i] += 1
    return nb


@njit(cache=True, error_model="numpy")
def _nl_scan(i, only_greater, Bd, L, w, nc, cellc, head, nxt, nb, nbn):
    """Add every ``j`` (``j > i`` if ``only_greater``) whose ball overlaps ``i``'s to both
    lists, once per periodic image. Returns ``nb``."""
    bx = Bd[i, 0]
    by = Bd[i, 1]
    bz = Bd[i, 2]
    Ri = Bd[i, 3]
    for oz in range(-1, 2):
        cz = cellc[i, 2] + oz
        kz = 1
        if cz < 0:
            cz += nc
            kz = 0
        elif cz >= nc:
            cz -= nc
            kz = 2
        for oy in range(-1, 2):
            cy = cellc[i, 1] + oy
            ky = 1
            if cy < 0:
                cy += nc
                ky = 0
            elif cy >= nc:
                cy -= nc
                ky = 2
            base = (cz * nc + cy) * nc
            for ox in range(-1, 2):
                cx = cellc[i, 0] + ox
                kx = 1
                if cx < 0:
                    cx += nc
                    kx = 0
                elif cx >= nc:
                    cx -= nc
                    kx = 2
                s = kx + 3 * ky + 9 * kz
                sx = (kx - 1) * L
                sy = (ky - 1) * L
                sz = (kz - 1) * L
                j = head[base + cx]
                while j >= 0:
                    if j != i and (j > i or not only_greater):
                        dx = Bd[j, 0] + sx - bx
                        dy = Bd[j, 1] + sy - by
                        dz = Bd[j, 2] + sz - bz
                        R = Ri + Bd[j, 3]
                        if dx * dx + dy * dy + dz * dz < R * R:
                            nb = _nl_push(nb, nbn, i, 32 * j + s)
                            nb = _nl_push(nb, nbn, j, 32 * i + 26 - s)
                    j = nxt[j]
    return nb


@njit(cache=True, error_model="numpy")
def _nl_drop(i, nb, nbn):
    """Remove ``i`` from the lists of its neighbours and empty its own list."""
    for m in range(nbn[i]):
        j = nb[i, m] >> 5
        q = 0
        while q < nbn[j]:
            if (nb[j, q] >> 5) == i:
                nbn[j] -= 1
                nb[j, q] = nb[j, nbn[j]]
            else:
                q += 1
    nbn[i] = 0


@njit(cache=True, error_model="numpy")
def _find_next(i, t, P, Bd, kg, nb, nbn, sh, ev_t, ev_p, barg, bkey, hkey, hpos):
    """Schedule the earliest event of sphere ``i`` at or after time ``t`` (Skoge-Donev).

    Only the spheres of ``i``'s neighbour list are examined; without a collision before it,
    the event is the list update (code -2) at which ``i`` leaves its bounding ball. ``P``
    rows hold position at local time ``tl``, velocity, ``tl`` and the radius at the segment
    start ``r0``; radii grow as ``r0 (1 + kg t)``. A collision partner ``j`` is taken only
    if the collision comes before ``j``'s own scheduled event; the event is then made
    symmetric (``j`` gets it too) and ``j``'s former partner, if any, is left with a *check*
    at its old time. Writes ``ev_t[i]``, ``ev_p[i]``; the caller updates the queue for ``i``
    (:func:`_q_set`).
    """
    dti = t - P[i, P_TL]
    vxi = P[i, P_VX]
    vyi = P[i, P_VY]
    vzi = P[i, P_VZ]
    xi = P[i, P_X] + vxi * dti
    yi = P[i, P_Y] + vyi * dti
    zi = P[i, P_Z] + vzi * dti
    ri0 = P[i, P_R]
    g = 1.0 + kg * t
    tau = _exit_time(xi - Bd[i, 0], yi - Bd[i, 1], zi - Bd[i, 2], vxi, vyi, vzi,
                     Bd[i, 3] - ri0 * g, ri0 * kg)
    best = t + tau
    t_nl = best
    bp = -1
    for m in range(nbn[i]):
        e = nb[i, m]
        j = e >> 5
        s = e & 31
        dtj = t - P[j, P_TL]
        vxj = P[j, P_VX]
        vyj = P[j, P_VY]
        vzj = P[j, P_VZ]
        dx = P[j, P_X] + vxj * dtj + sh[s, 0] - xi
        dy = P[j, P_Y] + vyj * dtj + sh[s, 1] - yi
        dz = P[j, P_Z] + vzj * dtj + sh[s, 2] - zi
        s0 = ri0 + P[j, P_R]
        tc = t + _pair_time(dx, dy, dz, vxj - vxi, vyj - vyi, vzj - vzi, s0 * g, s0 * kg,
                            best - t)
        if tc < best and tc < ev_t[j]:
            best = tc
            bp = j
    if bp >= 0:
        k = ev_p[bp]
        if k >= 0 and k != i:
            ev_p[k] = -1            # k's collision with bp is off: k re-checks at that time
        ev_t[bp] = best
        ev_p[bp] = i
        _q_set(bp, ev_t, barg, bkey, hkey, hpos)
        ev_t[i] = best
        ev_p[i] = bp
    else:
        ev_t[i] = t_nl
        ev_p[i] = -2


@njit(cache=True, error_model="numpy")
def _nl_set_ball(i, t, P, Bd, kg, L, w, nc, cellc, skin):
    """Bring ``i`` to time ``t``, fold it into the box, centre its ball there (radius
    ``r (1 + skin)``, at most ``w / 2``) and compute its cell."""
    dti = t - P[i, P_TL]
    for a in range(3):
        x = P[i, a] + P[i, 3 + a] * dti
        if x < 0.0:
            x += L
        elif x >= L:
            x -= L
        P[i, a] = x
        Bd[i, a] = x
        ci = int(x / w)
        if ci < 0:
            ci = 0
        elif ci >= nc:
            ci = nc - 1
        cellc[i, a] = ci
    P[i, P_TL] = t
    R = P[i, P_R] * (1.0 + kg * t) * (1.0 + skin)
    if R > 0.5 * w:
        R = 0.5 * w
    Bd[i, 3] = R


@njit(cache=True, error_model="numpy")
def _kinetic(vel):
    s = 0.0
    for i in range(vel.shape[0]):
        s += vel[i, 0] ** 2 + vel[i, 1] ** 2 + vel[i, 2] ** 2
    return 0.5 * s


@njit(cache=True, error_model="numpy")
def _phi(rad, L):
    s = 0.0
    for i in range(rad.shape[0]):
        s += rad[i] ** 3
    return 4.0 / 3.0 * np.pi * s / L ** 3


@njit(cache=True, error_model="numpy")
def _morton3(x, y, z):
    """Interleave the bits of three cell coordinates (< 2^21 each)."""
    code = 0
    for b in range(21):
        code |= ((x >> b) & 1) << (3 * b)
        code |= ((y >> b) & 1) << (3 * b + 1)
        code |= ((z >> b) & 1) << (3 * b + 2)
    return code


@njit(cache=True, error_model="numpy")
def _growth_k(rad, gr):
    """Relative growth rate ``kg`` with ``r_i(t) = r_i (1 + kg t)`` (``gr_i = kg r_i``)."""
    sr = 0.0
    sg = 0.0
    for i in range(rad.shape[0]):
        sr += rad[i]
        sg += gr[i]
    return sg / sr


@njit(cache=True, error_model="numpy")
def _grid(rad, kg, L, skin):
    """Cells per side (side ``w >= 2 rmax (1 + skin)``), the side, the time until the
    largest ball of skin ``skin / 2`` outgrows a cell (until the largest diameter does,
    when a single cell is left) and ``rmax``."""
    rmax = 0.0
    for i in range(rad.shape[0]):
        if rad[i] > rmax:
            rmax = rad[i]
    nc, w, tlim = _grid_r(rmax, kg, L, skin)
    return nc, w, tlim, rmax


@njit(cache=True, error_model="numpy")
def _grid_r(rmax, kg, L, skin):
    """:func:`_grid` for the largest radius ``rmax`` (relative growth rate ``kg``)."""
    nc = int(L / (2.0 * rmax * (1.0 + skin)))
    if nc < 1:
        nc = 1
    # a margin so that a rebuild right at the outgrow time makes progress
    while nc > 1 and 2.0 * rmax * (1.0 + 1e-9) >= L / nc:
        nc -= 1
    w = L / nc
    if kg > 0.0:
        tlim = (0.5 * w / (1.0 + 0.5 * skin) - rmax) / (kg * rmax)
        if tlim <= 0.0:
            tlim = (0.5 * w - rmax) / (kg * rmax)
    else:
        tlim = INF
    return nc, w, tlim


@njit(cache=True, error_model="numpy")
def _time_to_phi(rad, kg, L, phi_target):
    """Time at which the packing fraction reaches ``phi_target`` (radii grow in proportion)."""
    phi = _phi(rad, L)
    if phi >= phi_target:
        return 0.0
    if kg <= 0.0:
        return INF
    return ((phi_target / phi) ** (1.0 / 3.0) - 1.0) / kg


@njit(cache=True, error_model="numpy")
def _cycle(pos, vel, rad, gr, L, n_target, phi_target, counters):
    """Run ``n_target`` events (one cycle). Spheres are synchronised on entry and exit.

    Events are counted as in the Skoge-Donev code: a collision is two events (the collision
    and the partner's check), a neighbour-list update one, a check one. The ``N`` checks that
    set up the calendar at the start of a segment are not counted. At the start of a segment
    the spheres are copied into ``P`` in cell order (memory locality) and copied back at its
    end; a segment ends with the cycle, at ``phi_target``, or when the cell grid cannot be
    coarsened in place (one cell left).

    Returns (status, dt, virial, ncoll) where status is ST_CHUNK normally, ST_PHI if the
    packing fraction target was hit (then the cycle is cut there) or ST_BOX.
    """
    n = pos.shape[0]
    P = np.empty((n, N_P))
    cellc = np.empty((n, 3), np.int32)
    cidx = np.empty(n, np.int64)
    nxt = np.empty(n, np.int32)
    prv = np.empty(n, np.int32)
    ev_t = np.empty(n)
    ev_p = np.empty(n, np.int32)
    nblk = (n + QB - 1) >> QSHIFT
    barg = np.empty(nblk, np.int32)
    bkey = np.empty(nblk)
    hpos = np.empty(nblk, np.int32)
    hkey = np.empty(2 * nblk + 8)
    Bd = np.empty((n, 4))
    nb = np.empty((n, NL_CAP0), np.int32)
    nbn = np.zeros(n, np.int32)
    sh = _shift_table(L)
    status = ST_CHUNK
    done = 0
    dt_total = 0.0
    virial = 0.0
    ncoll = 0
    kg = _growth_k(rad, gr)
    t_phi = _time_to_phi(rad, kg, L, phi_target) if phi_target > 0.0 else INF
    if t_phi == 0.0:
        return ST_PHI, 0.0, 0.0, 0
    while done < n_target:
        skin = _skin(_phi(rad, L))
        nc, w, tlim, rmax = _grid(rad, kg, L, skin)
        if nc == 1 and 2.0 * rmax >= L:
            status = ST_BOX
            break
        # sort spheres by the Morton (Z-order) code of their cell, copy into P: the 27
        # cells of a neighbourhood then lie in few nearby stretches of memory
        for i in range(n):
            cz = min(max(int(pos[i, 2] / w), 0), nc - 1)
            cy = min(max(int(pos[i, 1] / w), 0), nc - 1)
            cx = min(max(int(pos[i, 0] / w), 0), nc - 1)
            cidx[i] = _morton3(cx, cy, cz)
        perm = np.argsort(cidx, kind="mergesort")
        for k in range(n):
            i = perm[k]
            P[k, P_X] = pos[i, 0]
            P[k, P_Y] = pos[i, 1]
            P[k, P_Z] = pos[i, 2]
            P[k, P_VX] = vel[i, 0]
            P[k, P_VY] = vel[i, 1]
            P[k, P_VZ] = vel[i, 2]
            P[k, P_TL] = 0.0
            P[k, P_R] = rad[i]
        head = np.empty(nc * nc * nc, np.int32)
        for i in range(n):
            _nl_set_ball(i, 0.0, P, Bd, kg, L, w, nc, cellc, skin)
        _build_cells(Bd, nc, w, cellc, head, nxt, prv)
        nbn[:] = 0
        for i in range(n):
            nb = _nl_scan(i, True, Bd, L, w, nc, cellc, head, nxt, nb, nbn)
        counters[C_REBUILD] += 1
        t = 0.0
        ev_t[:] = 0.0
        ev_p[:] = -1
        _q_init(ev_t, barg, bkey, hkey, hpos)
        setup = n                    # the N set-up checks are not counted
        t_stop = tlim if tlim < t_phi else t_phi
        hit_limit = False
        while done < n_target:
            i = barg[int(hkey[7])]
            te = ev_t[i]
            _prefetch_next(P, Bd, nb, ev_t, ev_p, barg, hkey, nblk)
            if te > t_stop:
                if t_stop == tlim and tlim < t_phi:
                    # the largest ball would outgrow a cell: a coarser grid of the ball
                    # centres, in place (balls, lists and the calendar stay valid)
                    g = 1.0 + kg * tlim
                    nc2, w2, tl2 = _grid_r(rmax * g, kg / g, L, skin)
                    if nc2 < nc:
                        nc = nc2
                        w = w2
                        tlim = tlim + tl2
                        head = np.empty(nc * nc * nc, np.int32)
                        _build_cells(Bd, nc, w, cellc, head, nxt, prv)
                        counters[C_REBUILD] += 1
                        t_stop = tlim if tlim < t_phi else t_phi
                        continue
                hit_limit = True
                break
            t = te
            p = ev_p[i]
            if setup > 0:
                setup -= 1
            else:
                done += 1
            if p >= 0:
                # collision of i and p at time t
                j = p
                _prefetch_list(P, ev_t, nb, nbn, j)     # j's check comes next
                _prefetch_list(P, ev_t, nb, nbn, i)
                dti = t - P[i, P_TL]
                dtj = t - P[j, P_TL]
                for ax in range(3):
                    P[i, ax] += P[i, 3 + ax] * dti
                    P[j, ax] += P[j, 3 + ax] * dtj
                P[i, P_TL] = t
                P[j, P_TL] = t
                dx = P[j, P_X] - P[i, P_X]
                dy = P[j, P_Y] - P[i, P_Y]
                dz = P[j, P_Z] - P[i, P_Z]
                dx -= L * np.round(dx / L)
                dy -= L * np.round(dy / L)
                dz -= L * np.round(dz / L)
                dist = np.sqrt(dx * dx + dy * dy + dz * dz)
                nx = dx / dist
                ny = dy / dist
                nz = dz / dist
                u = ((P[j, P_VX] - P[i, P_VX]) * nx + (P[j, P_VY] - P[i, P_VY]) * ny
                     + (P[j, P_VZ] - P[i, P_VZ]) * nz)
                s0 = P[i, P_R] + P[j, P_R]
                a = kg * s0
                J = a - u                # u' = 2a - u: elastic in the growing frame; unit masses
                P[i, P_VX] -= J * nx
                P[i, P_VY] -= J * ny
                P[i, P_VZ] -= J * nz
                P[j, P_VX] += J * nx
                P[j, P_VY] += J * ny
                P[j, P_VZ] += J * nz
                virial += s0 * (1.0 + kg * t) * J
                ncoll += 1
                counters[C_COLL] += 1
                # j still holds the event at time t, so i cannot pick j again here
                _find_next(i, t, P, Bd, kg, nb, nbn, sh, ev_t, ev_p, barg, bkey, hkey, hpos)
                _q_set(i, ev_t, barg, bkey, hkey, hpos)
                ev_p[j] = -1             # j: check at time t (comes up next)
            else:
                if p == -1:
                    counters[C_CHECK] += 1
                else:
                    # neighbour-list update: i left its bounding ball
                    _nl_drop(i, nb, nbn)
                    c_old = (cellc[i, 2] * nc + cellc[i, 1]) * nc + cellc[i, 0]
                    _nl_set_ball(i, t, P, Bd, kg, L, w, nc, cellc, skin)
                    c_new = (cellc[i, 2] * nc + cellc[i, 1]) * nc + cellc[i, 0]
                    if c_new != c_old:
                        _cell_remove(i, c_old, head, nxt, prv)
                        _cell_insert(i, c_new, head, nxt, prv)
                    nb = _nl_scan(i, False, Bd, L, w, nc, cellc, head, nxt, nb, nbn)
                    counters[C_TRANSFER] += 1
                _find_next(i, t, P, Bd, kg, nb, nbn, sh, ev_t, ev_p, barg, bkey, hkey, hpos)
                _q_set(i, ev_t, barg, bkey, hkey, hpos)
        if hit_limit:
            t = t_stop
        # synchronise to t, fold the growth, copy back in the caller's order
        g = 1.0 + kg * t
        for k in range(n):
            i = perm[k]
            dt = t - P[k, P_TL]
            for ax in range(3):
                x = P[k, ax] + P[k, 3 + ax] * dt
                if x < 0.0 or x >= L:
                    x = x % L
                    if x >= L:
                        x = 0.0
                pos[i, ax] = x
                vel[i, ax] = P[k, 3 + ax]
            rad[i] = P[k, P_R] * g
        kg = kg / g                          # same absolute rates gr, larger radii
        dt_total += t
        if hit_limit and t_stop == t_phi:
            status = ST_PHI
            break
        t_phi = t_phi - t
    counters[C_EVENTS] += done
    return status, dt_total, virial, ncoll


@njit(cache=True, error_model="numpy")
def run(pos, vel, rad, gr, L, events_per_cycle, n_cycles, rescale, v_rms,
        p_target, phi_target, max_events, max_collisions, counters, clock, log):
    """Run up to ``n_cycles`` cycles of ``events_per_cycle * N`` events each.

    Parameters
    ----------
    pos, vel : (N, 3) float64
        Positions (box side ``L``) and velocities, synchronised; modified in place.
    rad, gr : (N,) float64
        Radii now and their growth rates (length per unit time); ``rad`` modified in place.
    rescale : bool
        Rescale velocities to ``v_rms`` (r.m.s. speed) after each cycle.
    p_target, phi_target : float
        Stop once a cycle's reduced pressure reaches ``p_target`` (``<= 0``: never) or when the
        packing fraction reaches ``phi_target`` exactly (``<= 0``: never).
    max_events, max_collisions : int
        Budgets on the totals in ``counters`` (``<= 0``: none), checked after each cycle.
    counters : (N_COUNTERS,) int64, updated in place.
    clock : (1,) float64, total simulated time, updated in place.
    log : (n_cycles, N_LOG) float64, one row per cycle run.

    Returns
    -------
    (status, cycles_run)
    """
    n = pos.shape[0]
    n_target = events_per_cycle * n
    status = ST_CHUNK
    k = 0
    while k < n_cycles:
        ke0 = _kinetic(vel)
        st, dt, virial, ncoll = _cycle(pos, vel, rad, gr, L, n_target, phi_target,
                                       counters)
        ke1 = _kinetic(vel)
        kt = (ke0 + ke1) / (3.0 * n)       # (2/3) KE / N, mean of start and end
        clock[0] += dt
        p = 1.0 + virial / (3.0 * n * kt * dt) if dt > 0.0 else np.nan
        log[k, L_PHI] = _phi(rad, L)
        log[k, L_P] = p
        log[k, L_DT] = dt
        log[k, L_VIRIAL] = virial
        log[k, L_KT] = kt
        log[k, L_NCOLL] = ncoll
        log[k, L_TIME] = clock[0]
        counters[C_CYCLES] += 1
        k += 1
        if rescale and ke1 > 0.0:
            f = v_rms / np.sqrt(2.0 * ke1 / n)
            for i in range(n):
                for a in range(3):
                    vel[i, a] *= f
        if st != ST_CHUNK:
            status = st
            break
        if p_target > 0.0 and p >= p_target:
            status = ST_PRESSURE
            break
        if max_events > 0 and counters[C_EVENTS] >= max_events:
            status = ST_EVENTS
            break
        if max_collisions > 0 and counters[C_COLL] >= max_collisions:
            status = ST_COLLISIONS
            break
    return status, k


# ----------------------------------------------------------------------------- set-up / checks
@njit(cache=True, error_model="numpy")
def rsa(cand, rad, L, placed_pos, n_placed):
    """Random sequential addition: try candidates in order for spheres ``n_placed..N-1``.

    ``cand`` is (M, 3) uniform in the box; ``placed_pos`` (N, 3) receives accepted centres.
    Returns (n_placed, candidates used). Uses a cell grid of side >= the largest diameter.
    """
    n = rad.shape[0]
    rmax = rad.max()
    nc = int(L / (2.0 * rmax))
    if nc < 1:
        nc = 1
    w = L / nc
    head = -np.ones(nc * nc * nc, np.int64)
    nxt = -np.ones(n, np.int64)
    for i in range(n_placed):
        cx = min(int(placed_pos[i, 0] / w), nc - 1)
        cy = min(int(placed_pos[i, 1] / w), nc - 1)
        cz = min(int(placed_pos[i, 2] / w), nc - 1)
        c = (cz * nc + cy) * nc + cx
        nxt[i] = head[c]
        head[c] = i
    used = 0
    m = cand.shape[0]
    while n_placed < n and used < m:
        x = cand[used, 0]
        y = cand[used, 1]
        z = cand[used, 2]
        used += 1
        ri = rad[n_placed]
        cx0 = min(int(x / w), nc - 1)
        cy0 = min(int(y / w), nc - 1)
        cz0 = min(int(z / w), nc - 1)
        ok = True
        for oz in range(-1, 2):
            if not ok:
                break
            cz = (cz0 + oz) % nc
            for oy in range(-1, 2):
                if not ok:
                    break
                cy = (cy0 + oy) % nc
                for ox in range(-1, 2):
                    cx = (cx0 + ox) % nc
                    j = head[(cz * nc + cy) * nc + cx]
                    while j >= 0:
                        dx = placed_pos[j, 0] - x
                        dy = placed_pos[j, 1] - y
                        dz = placed_pos[j, 2] - z
                        dx -= L * np.round(dx / L)
                        dy -= L * np.round(dy / L)
                        dz -= L * np.round(dz / L)
                        s = ri + rad[j]
                        if dx * dx + dy * dy + dz * dz <= s * s:
                            ok = False
                            break
                        j = nxt[j]
                    if not ok:
                        break
        if ok:
            placed_pos[n_placed, 0] = x
            placed_pos[n_placed, 1] = y
            placed_pos[n_placed, 2] = z
            c = (cz0 * nc + cy0) * nc + cx0
            nxt[n_placed] = head[c]
            head[c] = n_placed
            n_placed += 1
    return n_placed, used


@njit(cache=True, error_model="numpy")
def min_gap_ratio(pos, rad, L):
    """Smallest ``|r_ij| / (r_i + r_j)`` over all pairs (periodic box side ``L``).

    Pairs farther apart than ``2 max(r)`` (one cell) are not examined; returns ``inf`` when no
    pair is that close. For ``L < 3 * 2 max(r)`` all pairs and 27 images are examined.
    """
    n = pos.shape[0]
    rmax = rad.max()
    nc = int(L / (2.0 * rmax))
    best = INF
    if nc < 3:
        for i in range(n):
            for j in range(i + 1, n):
                for sx in range(-1, 2):
                    for sy in range(-1, 2):
                        for sz in range(-1, 2):
                            dx = pos[j, 0] - pos[i, 0] + sx * L
                            dy = pos[j, 1] - pos[i, 1] + sy * L
                            dz = pos[j, 2] - pos[i, 2] + sz * L
                            r = np.sqrt(dx * dx + dy * dy + dz * dz) / (rad[i] + rad[j])
                            if r < best:
                                best = r
        return best
    w = L / nc
    head = -np.ones(nc * nc * nc, np.int64)
    nxt = -np.ones(n, np.int64)
    cells = np.empty((n, 3), np.int64)
    for i in range(n):
        for a in range(3):
            x = pos[i, a] % L
            ci = int(x / w)
            if ci >= nc:
                ci = nc - 1
            cells[i, a] = ci
        c = (cells[i, 2] * nc + cells[i, 1]) * nc + cells[i, 0]
        nxt[i] = head[c]
        head[c] = i
    for i in range(n):
        for oz in range(-1, 2):
            cz = (cells[i, 2] + oz) % nc
            for oy in range(-1, 2):
                cy = (cells[i, 1] + oy) % nc
                for ox in range(-1, 2):
                    cx = (cells[i, 0] + ox) % nc
                    j = head[(cz * nc + cy) * nc + cx]
                    while j >= 0:
                        if j > i:
                            dx = pos[j, 0] - pos[i, 0]
                            dy = pos[j, 1] - pos[i, 1]
                            dz = pos[j, 2] - pos[i, 2]
                            dx -= L * np.round(dx / L)
                            dy -= L * np.round(dy / L)
                            dz -= L * np.round(dz / L)
                            r = np.sqrt(dx * dx + dy * dy + dz * dz) / (rad[i] + rad[j])
                            if r < best:
                                best = r
                        j = nxt[j]
    return best
