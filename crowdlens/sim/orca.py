"""ORCA (Optimal Reciprocal Collision Avoidance) for agent-agent avoidance, batched.

Implements the velocity selection of van den Berg, Guy, Lin & Manocha, "Reciprocal
n-Body Collision Avoidance" (ISRR 2009 / Springer STAR 70, 2011) with the exact
semantics of their RVO2 C++ library (``Agent::computeNeighbors`` +
``Agent::computeNewVelocity``, ``linearProgram1/2/3``), restricted to agents (no
static obstacles, so ``numObstLines = 0``).

Units and frames: positions in metres, velocities in m/s, times in seconds, all in
the world frame (any fixed Cartesian frame works: the maths is translation- and
rotation-equivariant up to floating-point rounding).

Per agent ``i`` (what agent i's own RVO2 simulator would compute for it):

1. Neighbours: the ``max_neighbors`` closest other agents ``j`` with
   ``|p_j - p_i|² < neighbor_dist²`` that are active and visible, ordered by
   increasing distance (RVO2's insertion sort; exact distance ties keep index order,
   where RVO2's order would depend on its k-d tree traversal).
2. One ORCA half-plane per neighbour, in that order. With ``p = p_j - p_i``,
   ``v = v_i - v_j`` and the combined radius ``R = (r_i + s_i) + (r_j + s_i)``
   (``s_i`` = agent i's safety space, which pads every radius agent i sees): if not
   colliding (``|p|² > R²``) the velocity obstacle truncated at ``time_horizon`` (cut-off
   circle or legs), otherwise the one truncated at ``dt``; ``u`` is the smallest change of
   the relative velocity that leaves the obstacle and the line passes through
   ``v_i + u/2`` (each agent takes half the responsibility).
3. ``linearProgram2``: the velocity closest to the preferred velocity inside every
   half-plane and the speed disk ``|v| ≤ max_speed``; if infeasible at line k,
   ``linearProgram3`` from line k on: the velocity in the disk that minimises the
   largest penetration into the half-planes.

Design: this is the simulator's hot path (hundreds of episodes × a handful of agents,
every 0.25 s step). The work per agent is tiny and branchy (an insertion sort and an
incremental LP whose control flow depends on the data), which vectorises badly in
numpy; so one ``numba.njit(cache=True)`` kernel loops over the flattened batch of
episodes and their agents in compiled code, with per-call scratch buffers of size
``max_neighbors`` (no allocation per agent). The per-agent solver and
``linearProgram1`` are inlined at numba-IR level (~15 % faster; ``linearProgram2/3``
are not, as inlining them too costs compile time without a measurable gain). The
kernel is serial (``parallel=True`` was tried: with 2 cores shared with other work,
OpenMP's thread barrier made a (256, 6) call ~20× slower) but releases the GIL. The
Python wrapper only validates shapes, fills defaults and flattens leading dimensions,
which keeps a batch-1 call cheap (~8 µs, of which ~3 µs in the kernel).
Arithmetic is float64 (RVO2 uses float32), with RVO2's ``RVO_EPSILON = 1e-5``; the
order of operations follows RVO2 (e.g. ``w / |w|`` as ``w * (1 / |w|)``).

One deviation from RVO2: in the colliding branch RVO2 divides by ``|w|`` with
``w = v - p/dt``, which is NaN when ``w = 0`` exactly (e.g. two coincident agents with
equal velocities); here ``w/|w|`` is then replaced by ``-p/|p|`` (push straight apart),
or by ``±(1, 0)`` split by agent index if the centres coincide too.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["RVO_EPSILON", "orca_velocities"]

RVO_EPSILON = 1e-5
"""RVO2's tolerance for (almost) parallel lines."""


# --------------------------------------------------------------------------- LPs
# Lines are stored as two (K, 2) arrays: a point on the line and its unit direction.
# The permitted half-plane lies to the left of the direction, as in RVO2.


@numba.njit(cache=True, error_model="numpy", nogil=True, inline="always")
def _linear_program1(
    lp: NDArray[np.float64],
    ld: NDArray[np.float64],
    line_no: int,
    radius: float,
    optx: float,
    opty: float,
    direction_opt: bool,
) -> tuple[bool, float, float]:
    """RVO2 ``linearProgram1``: optimum on line ``line_no`` subject to lines < line_no and the disk.

    Returns ``(ok, x, y)``; when ``ok`` is False the point is meaningless.
    """
    px = lp[line_no, 0]
    py = lp[line_no, 1]
    dx = ld[line_no, 0]
    dy = ld[line_no, 1]
    dot = px * dx + py * dy
    disc = dot * dot + radius * radius - (px * px + py * py)
    if disc < 0.0:
        # The speed circle fully invalidates this line.
        return False, 0.0, 0.0
    sqrt_disc = math.sqrt(disc)
    t_left = -dot - sqrt_disc
    t_right = -dot + sqrt_disc

    for i in range(line_no):
        idx = ld[i, 0]
        idy = ld[i, 1]
        denominator = dx * idy - dy * idx
        numerator = idx * (py - lp[i, 1]) - idy * (px - lp[i, 0])
        if abs(denominator) <= RVO_EPSILON:
            # Lines line_no and i are (almost) parallel.
            if numerator < 0.0:
                return False, 0.0, 0.0
            continue
        t = numerator / denominator
        if denominator >= 0.0:
            # Line i bounds line line_no on the right.
            t_right = min(t_right, t)
        else:
            # Line i bounds line line_no on the left.
            t_left = max(t_left, t)
        if t_left > t_right:
            return False, 0.0, 0.0

    if direction_opt:
        # Optimise direction: take the extreme of the segment along opt.
        if optx * dx + opty * dy > 0.0:
            return True, px + t_right * dx, py + t_right * dy
        return True, px + t_left * dx, py + t_left * dy
    # Optimise closest point: clamp the projection of opt onto the segment.
    t = dx * (optx - px) + dy * (opty - py)
    if t < t_left:
        return True, px + t_left * dx, py + t_left * dy
    if t > t_right:
        return True, px + t_right * dx, py + t_right * dy
    return True, px + t * dx, py + t * dy


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _linear_program2(
    lp: NDArray[np.float64],
    ld: NDArray[np.float64],
    n_lines: int,
    radius: float,
    optx: float,
    opty: float,
    direction_opt: bool,
) -> tuple[int, float, float]:
    """RVO2 ``linearProgram2`` over the first ``n_lines`` lines and the disk of ``radius``.

    Returns ``(fail, x, y)``: ``fail == n_lines`` on success, else the index of the line at
    which the program became infeasible, with the optimum over the lines before it.
    """
    if direction_opt:
        # opt is a unit direction here.
        rx = optx * radius
        ry = opty * radius
    elif optx * optx + opty * opty > radius * radius:
        # Closest point and opt outside the circle: start from its radial projection.
        inv = 1.0 / math.sqrt(optx * optx + opty * opty)
        rx = optx * inv * radius
        ry = opty * inv * radius
    else:
        rx = optx
        ry = opty

    for i in range(n_lines):
        # det(direction, point - result) > 0: result violates constraint i.
        if ld[i, 0] * (lp[i, 1] - ry) - ld[i, 1] * (lp[i, 0] - rx) > 0.0:
            ok, nx, ny = _linear_program1(lp, ld, i, radius, optx, opty, direction_opt)
            if not ok:
                return i, rx, ry
            rx = nx
            ry = ny
    return n_lines, rx, ry


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _linear_program3(
    lp: NDArray[np.float64],
    ld: NDArray[np.float64],
    n_lines: int,
    begin_line: int,
    radius: float,
    rx: float,
    ry: float,
    proj_p: NDArray[np.float64],
    proj_d: NDArray[np.float64],
) -> tuple[float, float]:
    """RVO2 ``linearProgram3`` with ``numObstLines = 0``: minimise the largest penetration.

    ``proj_p``/``proj_d`` are scratch buffers with at least ``n_lines`` rows.
    """
    distance = 0.0
    for i in range(begin_line, n_lines):
        dix = ld[i, 0]
        diy = ld[i, 1]
        pix = lp[i, 0]
        piy = lp[i, 1]
        if dix * (piy - ry) - diy * (pix - rx) > distance:
            # Result violates line i by more than the current max penetration: project the
            # earlier lines onto line i (the bisectors of equal penetration).
            n_proj = 0
            for j in range(i):
                djx = ld[j, 0]
                djy = ld[j, 1]
                determinant = dix * djy - diy * djx
                if abs(determinant) <= RVO_EPSILON:
                    if dix * djx + diy * djy > 0.0:
                        # Parallel, same direction: line j adds no constraint.
                        continue
                    # Parallel, opposite directions: the mid line.
                    qx = 0.5 * (pix + lp[j, 0])
                    qy = 0.5 * (piy + lp[j, 1])
                else:
                    s = (djx * (piy - lp[j, 1]) - djy * (pix - lp[j, 0])) / determinant
                    qx = pix + s * dix
                    qy = piy + s * diy
                ex = djx - dix
                ey = djy - diy
                inv = 1.0 / math.sqrt(ex * ex + ey * ey)
                proj_p[n_proj, 0] = qx
                proj_p[n_proj, 1] = qy
                proj_d[n_proj, 0] = ex * inv
                proj_d[n_proj, 1] = ey * inv
                n_proj += 1

            # Maximise along the inward normal of line i.
            fail, nx, ny = _linear_program2(proj_p, proj_d, n_proj, radius, -diy, dix, True)
            if fail >= n_proj:
                rx = nx
                ry = ny
            # else: only floating-point error can make this fail; keep the current result.
            distance = dix * (piy - ry) - diy * (pix - rx)
    return rx, ry


# ------------------------------------------------------------------ agent kernel


@numba.njit(cache=True, error_model="numpy", nogil=True, inline="always")
def _solve_episode(
    m: int,
    pos: NDArray[np.float64],
    vel: NDArray[np.float64],
    rad: NDArray[np.float64],
    pref: NDArray[np.float64],
    vmax: NDArray[np.float64],
    safety: NDArray[np.float64],
    hidden: NDArray[np.bool_],
    inactive: NDArray[np.bool_],
    neighbor_dist_sq: float,
    max_neighbors: int,
    inv_time_horizon: float,
    inv_time_step: float,
    out: NDArray[np.float64],
    nb_dsq: NDArray[np.float64],
    nb_idx: NDArray[np.int64],
    lp: NDArray[np.float64],
    ld: NDArray[np.float64],
    proj_p: NDArray[np.float64],
    proj_d: NDArray[np.float64],
) -> None:
    """New velocities of every agent of episode ``m`` into ``out[m]`` (scratch of size max_neighbors)."""
    n_agents = pos.shape[1]
    for i in range(n_agents):
        if inactive[m, i]:
            out[m, i, 0] = 0.0
            out[m, i, 1] = 0.0
            continue
        pix = pos[m, i, 0]
        piy = pos[m, i, 1]

        # Neighbours: RVO2's insertAgentNeighbor (sorted insertion, range shrinks once full).
        n_nb = 0
        if max_neighbors > 0:
            range_sq = neighbor_dist_sq
            for j in range(n_agents):
                if j == i or inactive[m, j] or hidden[m, j]:
                    continue
                ddx = pix - pos[m, j, 0]
                ddy = piy - pos[m, j, 1]
                dsq = ddx * ddx + ddy * ddy
                if dsq < range_sq:
                    if n_nb < max_neighbors:
                        n_nb += 1
                    k = n_nb - 1
                    while k != 0 and dsq < nb_dsq[k - 1]:
                        nb_dsq[k] = nb_dsq[k - 1]
                        nb_idx[k] = nb_idx[k - 1]
                        k -= 1
                    nb_dsq[k] = dsq
                    nb_idx[k] = j
                    if n_nb == max_neighbors:
                        range_sq = nb_dsq[n_nb - 1]

        # One ORCA line per neighbour, closest first.
        vix = vel[m, i, 0]
        viy = vel[m, i, 1]
        ri = rad[m, i] + safety[m, i]
        for k in range(n_nb):
            j = nb_idx[k]
            rpx = pos[m, j, 0] - pix
            rpy = pos[m, j, 1] - piy
            rvx = vix - vel[m, j, 0]
            rvy = viy - vel[m, j, 1]
            dist_sq = rpx * rpx + rpy * rpy
            combined = ri + (rad[m, j] + safety[m, i])
            combined_sq = combined * combined

            if dist_sq > combined_sq:
                # No collision: velocity obstacle truncated at the time horizon.
                wx = rvx - inv_time_horizon * rpx
                wy = rvy - inv_time_horizon * rpy
                w_len_sq = wx * wx + wy * wy
                dot1 = wx * rpx + wy * rpy
                if dot1 < 0.0 and dot1 * dot1 > combined_sq * w_len_sq:
                    # Project on the cut-off circle.
                    w_len = math.sqrt(w_len_sq)
                    inv = 1.0 / w_len
                    uwx = wx * inv
                    uwy = wy * inv
                    dirx = uwy
                    diry = -uwx
                    scale = combined * inv_time_horizon - w_len
                    ux = scale * uwx
                    uy = scale * uwy
                else:
                    # Project on the legs.
                    leg = math.sqrt(dist_sq - combined_sq)
                    inv = 1.0 / dist_sq
                    if rpx * wy - rpy * wx > 0.0:
                        # Left leg.
                        dirx = (rpx * leg - rpy * combined) * inv
                        diry = (rpx * combined + rpy * leg) * inv
                    else:
                        # Right leg.
                        dirx = -((rpx * leg + rpy * combined) * inv)
                        diry = -((-rpx * combined + rpy * leg) * inv)
                    dot2 = rvx * dirx + rvy * diry
                    ux = dot2 * dirx - rvx
                    uy = dot2 * diry - rvy
            else:
                # Collision: velocity obstacle truncated at one time step.
                wx = rvx - inv_time_step * rpx
                wy = rvy - inv_time_step * rpy
                w_len = math.sqrt(wx * wx + wy * wy)
                if w_len > 0.0:
                    inv = 1.0 / w_len
                    uwx = wx * inv
                    uwy = wy * inv
                else:
                    # RVO2 would produce NaN here; push straight apart instead.
                    p_len = math.sqrt(dist_sq)
                    if p_len > 0.0:
                        uwx = -rpx / p_len
                        uwy = -rpy / p_len
                    else:
                        uwx = 1.0 if i < j else -1.0
                        uwy = 0.0
                dirx = uwy
                diry = -uwx
                scale = combined * inv_time_step - w_len
                ux = scale * uwx
                uy = scale * uwy

            lp[k, 0] = vix + 0.5 * ux
            lp[k, 1] = viy + 0.5 * uy
            ld[k, 0] = dirx
            ld[k, 1] = diry

        speed = vmax[m, i]
        fail, rx, ry = _linear_program2(lp, ld, n_nb, speed, pref[m, i, 0], pref[m, i, 1], False)
        if fail < n_nb:
            rx, ry = _linear_program3(lp, ld, n_nb, fail, speed, rx, ry, proj_p, proj_d)
        out[m, i, 0] = rx
        out[m, i, 1] = ry


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _orca_kernel(
    pos: NDArray[np.float64],
    vel: NDArray[np.float64],
    rad: NDArray[np.float64],
    pref: NDArray[np.float64],
    vmax: NDArray[np.float64],
    safety: NDArray[np.float64],
    hidden: NDArray[np.bool_],
    inactive: NDArray[np.bool_],
    neighbor_dist_sq: float,
    max_neighbors: int,
    inv_time_horizon: float,
    inv_time_step: float,
    out: NDArray[np.float64],
) -> None:
    """Serial kernel over the flattened batch (M, A, ·); scratch is allocated once per call."""
    k = max(max_neighbors, 1)
    nb_dsq = np.empty(k, dtype=np.float64)
    nb_idx = np.empty(k, dtype=np.int64)
    lp = np.empty((k, 2), dtype=np.float64)
    ld = np.empty((k, 2), dtype=np.float64)
    proj_p = np.empty((k, 2), dtype=np.float64)
    proj_d = np.empty((k, 2), dtype=np.float64)
    for m in range(pos.shape[0]):
        _solve_episode(
            m,
            pos,
            vel,
            rad,
            pref,
            vmax,
            safety,
            hidden,
            inactive,
            neighbor_dist_sq,
            max_neighbors,
            inv_time_horizon,
            inv_time_step,
            out,
            nb_dsq,
            nb_idx,
            lp,
            ld,
            proj_p,
            proj_d,
        )


# ------------------------------------------------------------------------ wrapper


_Scalar = TypeVar("_Scalar", bound=np.generic)


def _as_array(x: ArrayLike, shape: tuple[int, ...], dtype: type[_Scalar], name: str) -> NDArray[_Scalar]:
    """``x`` as a C-contiguous array of ``dtype`` and exactly ``shape`` (broadcasting if needed).

    The common cases (already the right array, or a scalar) avoid ``np.broadcast_to``,
    which alone would cost several µs per argument at batch 1.
    """
    a = np.asarray(x, dtype=dtype)
    if a.shape == shape:
        return a if a.flags.c_contiguous else np.ascontiguousarray(a)
    if a.ndim == 0:
        out = np.empty(shape, dtype=dtype)
        out.fill(a)
        return out
    try:
        return np.ascontiguousarray(np.broadcast_to(a, shape))
    except ValueError:
        raise ValueError(f"{name} has shape {a.shape}, expected {shape}") from None


def orca_velocities(
    positions: ArrayLike,
    velocities: ArrayLike,
    radii: ArrayLike,
    pref_velocities: ArrayLike,
    max_speeds: ArrayLike,
    *,
    neighbor_dist: float = 10.0,
    max_neighbors: int = 10,
    time_horizon: float = 5.0,
    dt: float = 0.25,
    safety_space: ArrayLike | None = None,
    visible: ArrayLike | None = None,
    active: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """ORCA new velocities of every agent, with RVO2's semantics (van den Berg et al. 2011).

    Each agent's result is what its own RVO2 simulator would compute for it (agents only,
    no static obstacles): it depends only on the current positions, velocities, radii,
    visibility and activity of all agents, and on its own preferred velocity, max speed and
    safety space. Integrating the result (``positions += new_velocities * dt``) is left to
    the caller.

    Args:
        positions: (..., A, 2) agent centres (m, world frame). Any leading batch shape,
            e.g. (B, A, 2) for B episodes of A agents, or plain (A, 2).
        velocities: (..., A, 2) current velocities (m/s, world frame).
        radii: (..., A) agent radii (m).
        pref_velocities: (..., A, 2) preferred velocities (m/s, world frame).
        max_speeds: (..., A) maximum speeds (m/s).
        neighbor_dist: Centre-to-centre distance (m) beyond which others are ignored
            (strictly: neighbours need distance² < neighbor_dist²).
        max_neighbors: Each agent considers at most this many closest others.
        time_horizon: Look-ahead of the velocity obstacles (s).
        dt: Simulation time step (s); the cut-off used when two agents already overlap.
        safety_space: (..., A) padding (m) that agent i adds to every radius it sees (its
            own and each neighbour's), so its combined radius with j is
            r_i + r_j + 2·safety_space[i]. Default 0.
        visible: (..., A) bool; agent j can be a neighbour of others only if visible[j]
            (an invisible agent is ignored by others but still avoids them). Default True.
        active: (..., A) bool; inactive agents (padding) are never neighbours and get zero
            velocity. Default True.

    Returns:
        (..., A, 2) float64 new velocities (m/s, world frame); speed ≤ max speed.

    Raises:
        ValueError: On inconsistent shapes or non-positive ``time_horizon``/``dt``, or
            negative ``max_neighbors``.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim < 2 or pos.shape[-1] != 2:
        raise ValueError(f"positions must have shape (..., A, 2), got {pos.shape}")
    vshape = pos.shape
    ashape = vshape[:-1]
    if not time_horizon > 0.0 or not dt > 0.0:
        raise ValueError("time_horizon and dt must be positive")
    max_neighbors = int(max_neighbors)
    if max_neighbors < 0:
        raise ValueError("max_neighbors must be non-negative")

    pos = np.ascontiguousarray(pos)
    vel = _as_array(velocities, vshape, np.float64, "velocities")
    pref = _as_array(pref_velocities, vshape, np.float64, "pref_velocities")
    rad = _as_array(radii, ashape, np.float64, "radii")
    vmax = _as_array(max_speeds, ashape, np.float64, "max_speeds")
    safety = np.zeros(ashape) if safety_space is None else _as_array(safety_space, ashape, np.float64, "safety_space")
    # The kernel takes the negations so that the defaults are a cheap np.zeros (np.ones is
    # a Python-level function costing ~2 µs, noticeable at batch 1).
    hidden = np.zeros(ashape, dtype=np.bool_)
    if visible is not None:
        np.logical_not(_as_array(visible, ashape, np.bool_, "visible"), out=hidden)
    inactive = np.zeros(ashape, dtype=np.bool_)
    if active is not None:
        np.logical_not(_as_array(active, ashape, np.bool_, "active"), out=inactive)

    out = np.empty(vshape, dtype=np.float64)
    out3 = out
    if len(vshape) != 3:
        # Flatten the leading dims to one episode axis (views: everything is C-contiguous).
        n_agents = ashape[-1]
        n_eps = pos.size // (2 * n_agents) if n_agents else 0
        shape3 = (n_eps, n_agents, 2)
        shape2 = (n_eps, n_agents)
        pos, vel, pref, out3 = (a.reshape(shape3) for a in (pos, vel, pref, out))
        rad, vmax, safety = (a.reshape(shape2) for a in (rad, vmax, safety))
        hidden, inactive = (a.reshape(shape2) for a in (hidden, inactive))
    nd = float(neighbor_dist)
    scalars = (nd * nd, max_neighbors, 1.0 / float(time_horizon), 1.0 / float(dt))
    _orca_kernel(pos, vel, rad, pref, vmax, safety, hidden, inactive, *scalars, out3)
    return out
