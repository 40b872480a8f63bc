"""Numba kernels of the Lubachevsky-Stillinger event-driven MD (see :mod:`synthetic.ls`).

Everything here sees plain contiguous float64 / int64 arrays. Lengths are in units of the
periodic box side ``L`` (the public module uses ``L = 1``), time in units where the held
r.m.s. speed is ``v_rms``.

Scheme
------
Each sphere holds exactly one scheduled event (a collision, a cell transfer or a *check*); a
4-ary min-heap over the N spheres orders them, its (key, sphere) pairs interleaved in one
float64 array so that a sift reads one cache line per level (the heap's random access is
what grows the cost per collision with N). Index arrays are int32 (half the memory traffic).
Scheduling follows the Skoge-Donev code: when sphere ``i`` predicts, a partner ``j`` is
accepted only if their collision comes before ``j``'s own event; the collision is then given
to both (``j``'s former partner ``k`` keeps its time but becomes a check), so collisions are
always symmetric. After a collision ``i`` re-predicts at once and ``j`` gets a check at the
same time, which re-predicts it next. A sphere re-predicts after every change of its
trajectory, and a pair's collision is missed only if one of the two has an earlier event, at
which it re-predicts. Events per cycle are counted as in that code (the collision and the
partner's check are two events), which matters for the jamming densities at fast growth.

Radii grow in proportion to themselves, ``r_i(t) = r_i (1 + kg t)`` (``kg = gr_i / r_i``, the
same for all spheres), with ``t`` measured from the last synchronisation (cycle start, or a
cell-grid rebuild). Cells have side ``w = L / nc`` larger than the largest diameter; when the
largest diameter reaches ``w`` all spheres are synchronised and the grid is rebuilt with fewer
cells (as in the Skoge-Donev code). At every (re)build the sphere records are copied in cell
order into one 64-byte row each, for memory locality, and copied back afterwards.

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
from numba import njit

INF = np.inf

# run() status codes (stop reasons); keep in sync with synthetic.ls.STOP_REASONS
ST_CHUNK = 0        # ran the requested number of cycles
ST_PRESSURE = 1     # reduced pressure reached the target
ST_PHI = 2          # packing fraction reached the target (exactly, mid-cycle)
ST_EVENTS = 3       # event budget spent
ST_COLLISIONS = 4   # collision budget spent
ST_BOX = 5          # the largest sphere reached the box side: cannot grow further

# counters layout (int64 array)
C_EVENTS, C_COLL, C_TRANSFER, C_CHECK, C_CYCLES, C_REBUILD = 0, 1, 2, 3, 4, 5
N_COUNTERS = 6

# per-cycle log columns (float64)
L_PHI, L_P, L_DT, L_VIRIAL, L_KT, L_NCOLL, L_TIME = 0, 1, 2, 3, 4, 5, 6
N_LOG = 7


# ----------------------------------------------------------------------------- heap
# 4-ary min-heap: slot k holds (event time, sphere index) at hkey[2 (k + 3)], hkey[2 (k + 3) + 1]
# (the index stored as a float, exact below 2^53); the offset of 3 slots puts the four
# children 4k+1 .. 4k+4 of a slot in one aligned 64-byte block. ``hpos`` is the slot of each
# sphere. ``ev_t`` is the authority; a sift places ``ev_t[i]`` of the moving sphere. (The
# ``heap`` argument is unused, kept so the call sites read as before.)
@njit(cache=True, error_model="numpy")
def _sift_up(heap, hkey, hpos, ev_t, k):
    i = int(hkey[2 * k + 7])
    ti = ev_t[i]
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
def _sift_down(heap, hkey, hpos, ev_t, k):
    n = hpos.shape[0]
    i = int(hkey[2 * k + 7])
    ti = ev_t[i]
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


@njit(cache=True, error_model="numpy")
def _update(heap, hkey, hpos, ev_t, i):
    k = hpos[i]
    if k > 0 and hkey[2 * ((k - 1) >> 2) + 6] > ev_t[i]:
        _sift_up(heap, hkey, hpos, ev_t, k)
    else:
        _sift_down(heap, hkey, hpos, ev_t, k)


@njit(cache=True, error_model="numpy")
def _heapify(heap, hkey, hpos, ev_t):
    n = hpos.shape[0]
    for k in range(n):
        hkey[2 * k + 6] = ev_t[k]
        hkey[2 * k + 7] = k
        hpos[k] = k
    for k in range((n - 2) // 4, -1, -1):
        _sift_down(heap, hkey, hpos, ev_t, k)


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


@njit(cache=True, error_model="numpy")
def _find_next(i, t, P, kg, L, w, nc, cellc, head, nxt, ev_t, ev_p, heap, hkey, hpos):
    """Schedule the earliest event of sphere ``i`` at or after time ``t`` (Skoge-Donev).

    ``P`` rows hold position at local time ``tl``, velocity, ``tl`` and the radius at the
    segment start ``r0``; radii grow as ``r0 (1 + kg t)``. A collision partner ``j`` is taken
    only if the collision comes before ``j``'s own scheduled event; the event is then made
    symmetric (``j`` gets it too) and ``j``'s former partner, if any, is left with a *check*
    at its old time. Writes ``ev_t[i]``, ``ev_p[i]``; the caller repositions ``i`` in the
    heap.
    """
    dti = t - P[i, P_TL]
    vxi = P[i, P_VX]
    vyi = P[i, P_VY]
    vzi = P[i, P_VZ]
    xi = P[i, P_X] + vxi * dti
    yi = P[i, P_Y] + vyi * dti
    zi = P[i, P_Z] + vzi * dti
    # cell crossing (transfer): code -2 - (2 axis + (1 if rightwards))
    tt_best = INF
    tp = -1
    for ax in range(3):
        if ax == 0:
            v = vxi
            xa = xi
        elif ax == 1:
            v = vyi
            xa = yi
        else:
            v = vzi
            xa = zi
        if v > 0.0:
            tt = ((cellc[i, ax] + 1) * w - xa) / v
            if tt < tt_best:
                tt_best = tt
                tp = -2 - (2 * ax + 1)
        elif v < 0.0:
            tt = (cellc[i, ax] * w - xa) / v
            if tt < tt_best:
                tt_best = tt
                tp = -2 - 2 * ax
    if tt_best < 0.0:
        tt_best = 0.0
    t_tr = t + tt_best
    best = t_tr                 # a collision after the transfer is of no use now
    bp = -1
    ri0 = P[i, P_R]
    g = 1.0 + kg * t
    cx0 = cellc[i, 0]
    cy0 = cellc[i, 1]
    cz0 = cellc[i, 2]
    for oz in range(-1, 2):
        cz = cz0 + oz
        sz = 0.0
        if cz < 0:
            cz += nc
            sz = -L
        elif cz >= nc:
            cz -= nc
            sz = L
        for oy in range(-1, 2):
            cy = cy0 + oy
            sy = 0.0
            if cy < 0:
                cy += nc
                sy = -L
            elif cy >= nc:
                cy -= nc
                sy = L
            base = (cz * nc + cy) * nc
            for ox in range(-1, 2):
                cx = cx0 + ox
                sx = 0.0
                if cx < 0:
                    cx += nc
                    sx = -L
                elif cx >= nc:
                    cx -= nc
                    sx = L
                j = head[base + cx]
                while j >= 0:
                    if j != i:
                        dtj = t - P[j, P_TL]
                        vxj = P[j, P_VX]
                        vyj = P[j, P_VY]
                        vzj = P[j, P_VZ]
                        dvx = vxj - vxi
                        dvy = vyj - vyi
                        dvz = vzj - vzi
                        dx = P[j, P_X] + vxj * dtj + sx - xi
                        dy = P[j, P_Y] + vyj * dtj + sy - yi
                        dz = P[j, P_Z] + vzj * dtj + sz - zi
                        s0 = ri0 + P[j, P_R]
                        tc = t + _pair_time(dx, dy, dz, dvx, dvy, dvz, s0 * g, s0 * kg,
                                            best - t)
                        if tc < best and tc < ev_t[j]:
                            best = tc
                            bp = j
                    j = nxt[j]
    if bp >= 0:
        k = ev_p[bp]
        if k >= 0 and k != i:
            ev_p[k] = -1            # k's collision with bp is off: k re-checks at that time
        ev_t[bp] = best
        ev_p[bp] = i
        _sift_up(heap, hkey, hpos, ev_t, hpos[bp])
        ev_t[i] = best
        ev_p[i] = bp
    else:
        ev_t[i] = t_tr
        ev_p[i] = tp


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
def _grid(rad, kg, L):
    """Cells per side and the time until the largest diameter outgrows a cell."""
    rmax = 0.0
    for i in range(rad.shape[0]):
        if rad[i] > rmax:
            rmax = rad[i]
    nc = int(L / (2.0 * rmax))
    if nc < 1:
        nc = 1
    # a margin so that a rebuild right at the outgrow time makes progress
    while nc > 1 and 2.0 * rmax * (1.0 + 1e-9) >= L / nc:
        nc -= 1
    w = L / nc
    if kg > 0.0:
        tlim = (0.5 * w - rmax) / (kg * rmax)
    else:
        tlim = INF
    return nc, w, tlim, rmax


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
    and the partner's check), a cell transfer one, a check one. The ``N`` checks that set up
    the calendar after a (re)build are not counted. At each (re)build the spheres are copied
    into ``P`` in cell order (memory locality) and copied back at the end of the segment.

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
    heap = np.empty(0, np.int32)             # unused (see the heap section)
    hpos = np.empty(n, np.int32)
    hkey = np.empty(2 * n + 8)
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
        nc, w, tlim, rmax = _grid(rad, kg, L)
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
        _build_cells(P, nc, w, cellc, head, nxt, prv)
        counters[C_REBUILD] += 1
        t = 0.0
        ev_t[:] = 0.0
        ev_p[:] = -1
        _heapify(heap, hkey, hpos, ev_t)
        setup = n                    # the N set-up checks are not counted
        t_stop = tlim if tlim < t_phi else t_phi
        hit_limit = False
        while done < n_target:
            i = int(hkey[7])
            te = ev_t[i]
            if te > t_stop:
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
                _find_next(i, t, P, kg, L, w, nc, cellc, head, nxt, ev_t, ev_p, heap, hkey,
                           hpos)
                _update(heap, hkey, hpos, ev_t, i)
                ev_p[j] = -1             # j: check at time t (comes up next)
            else:
                if p == -1:
                    counters[C_CHECK] += 1
                else:
                    # transfer to the neighbouring cell along axis ax
                    code = -2 - p
                    ax = code >> 1
                    right = code & 1
                    dti = t - P[i, P_TL]
                    for b in range(3):
                        P[i, b] += P[i, 3 + b] * dti
                    P[i, P_TL] = t
                    c_old = (cellc[i, 2] * nc + cellc[i, 1]) * nc + cellc[i, 0]
                    ci = cellc[i, ax]
                    if right == 1:
                        ci += 1
                        if ci >= nc:
                            ci = 0
                            P[i, ax] -= L
                    else:
                        ci -= 1
                        if ci < 0:
                            ci = nc - 1
                            P[i, ax] += L
                    cellc[i, ax] = ci
                    if nc > 1:
                        _cell_remove(i, c_old, head, nxt, prv)
                        c_new = (cellc[i, 2] * nc + cellc[i, 1]) * nc + cellc[i, 0]
                        _cell_insert(i, c_new, head, nxt, prv)
                    counters[C_TRANSFER] += 1
                _find_next(i, t, P, kg, L, w, nc, cellc, head, nxt, ev_t, ev_p, heap, hkey,
                           hpos)
                _update(heap, hkey, hpos, ev_t, i)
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
