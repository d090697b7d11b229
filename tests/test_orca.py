"""Tests of crowdlens.sim.orca: RVO2-semantics ORCA, batched numba kernel.

The kernel is checked against (a) a plain-Python, one-agent-at-a-time port of RVO2's
maths written independently in this file, (b) brute-force optima (exact candidate
enumeration for the feasible 2-D program, a dense polar grid for the infeasible one),
and (c) behavioural properties (no collisions, speed limits, batching, masks).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from crowdlens.sim.orca import orca_velocities

EPS = 1e-5  # RVO_EPSILON

Line = tuple[float, float, float, float]  # (point x, point y, direction x, direction y)


# ----------------------------------------------------------------- reference port


def _det(ax: float, ay: float, bx: float, by: float) -> float:
    return ax * by - ay * bx


def _ref_neighbors(pos: np.ndarray, i: int, neighbor_dist: float, max_neighbors: int, eligible: np.ndarray) -> list[int]:
    """The max_neighbors closest eligible others with d² < neighbor_dist², stable by index."""
    cands = []
    for j in range(len(pos)):
        if j == i or not eligible[j]:
            continue
        d2 = (pos[i, 0] - pos[j, 0]) ** 2 + (pos[i, 1] - pos[j, 1]) ** 2
        if d2 < neighbor_dist * neighbor_dist:
            cands.append((d2, j))
    cands.sort(key=lambda c: c[0])  # stable: ties keep index order
    return [j for _, j in cands[:max_neighbors]]


def _ref_line(pi, vi, ri, pj, vj, rj, tau: float, dt: float, i: int, j: int) -> Line:
    """The ORCA line of agent i induced by j (RVO2's computeNewVelocity body)."""
    px, py = pj[0] - pi[0], pj[1] - pi[1]
    vx, vy = vi[0] - vj[0], vi[1] - vj[1]
    dist_sq = px * px + py * py
    r = ri + rj
    r_sq = r * r
    if dist_sq > r_sq:
        inv_tau = 1.0 / tau
        wx, wy = vx - inv_tau * px, vy - inv_tau * py
        w_sq = wx * wx + wy * wy
        dot1 = wx * px + wy * py
        if dot1 < 0.0 and dot1 * dot1 > r_sq * w_sq:
            w_len = math.sqrt(w_sq)
            uwx, uwy = wx * (1.0 / w_len), wy * (1.0 / w_len)
            dx, dy = uwy, -uwx
            ux, uy = (r * inv_tau - w_len) * uwx, (r * inv_tau - w_len) * uwy
        else:
            leg = math.sqrt(dist_sq - r_sq)
            inv = 1.0 / dist_sq
            if _det(px, py, wx, wy) > 0.0:
                dx, dy = (px * leg - py * r) * inv, (px * r + py * leg) * inv
            else:
                dx, dy = -((px * leg + py * r) * inv), -((-px * r + py * leg) * inv)
            d2 = vx * dx + vy * dy
            ux, uy = d2 * dx - vx, d2 * dy - vy
    else:
        inv_dt = 1.0 / dt
        wx, wy = vx - inv_dt * px, vy - inv_dt * py
        w_len = math.sqrt(wx * wx + wy * wy)
        if w_len > 0.0:
            uwx, uwy = wx * (1.0 / w_len), wy * (1.0 / w_len)
        elif dist_sq > 0.0:
            uwx, uwy = -px / math.sqrt(dist_sq), -py / math.sqrt(dist_sq)
        else:
            uwx, uwy = (1.0 if i < j else -1.0), 0.0
        dx, dy = uwy, -uwx
        ux, uy = (r * inv_dt - w_len) * uwx, (r * inv_dt - w_len) * uwy
    return (vi[0] + 0.5 * ux, vi[1] + 0.5 * uy, dx, dy)


def _ref_lp1(lines: list[Line], no: int, radius: float, opt, direction_opt: bool):
    px, py, dx, dy = lines[no]
    dot = px * dx + py * dy
    disc = dot * dot + radius * radius - (px * px + py * py)
    if disc < 0.0:
        return None
    s = math.sqrt(disc)
    t_left, t_right = -dot - s, -dot + s
    for k in range(no):
        qx, qy, ex, ey = lines[k]
        den = _det(dx, dy, ex, ey)
        num = _det(ex, ey, px - qx, py - qy)
        if abs(den) <= EPS:
            if num < 0.0:
                return None
            continue
        t = num / den
        if den >= 0.0:
            t_right = min(t_right, t)
        else:
            t_left = max(t_left, t)
        if t_left > t_right:
            return None
    if direction_opt:
        t = t_right if opt[0] * dx + opt[1] * dy > 0.0 else t_left
    else:
        t = dx * (opt[0] - px) + dy * (opt[1] - py)
        if t < t_left:
            t = t_left
        elif t > t_right:
            t = t_right
    return (px + t * dx, py + t * dy)


def _ref_lp2(lines: list[Line], radius: float, opt, direction_opt: bool):
    if direction_opt:
        res = (opt[0] * radius, opt[1] * radius)
    elif opt[0] ** 2 + opt[1] ** 2 > radius * radius:
        inv = 1.0 / math.sqrt(opt[0] ** 2 + opt[1] ** 2)
        res = (opt[0] * inv * radius, opt[1] * inv * radius)
    else:
        res = (opt[0], opt[1])
    for k, (px, py, dx, dy) in enumerate(lines):
        if _det(dx, dy, px - res[0], py - res[1]) > 0.0:
            new = _ref_lp1(lines, k, radius, opt, direction_opt)
            if new is None:
                return k, res
            res = new
    return len(lines), res


def _ref_lp3(lines: list[Line], begin: int, radius: float, res):
    distance = 0.0
    for i in range(begin, len(lines)):
        pix, piy, dix, diy = lines[i]
        if _det(dix, diy, pix - res[0], piy - res[1]) > distance:
            proj: list[Line] = []
            for j in range(i):
                pjx, pjy, djx, djy = lines[j]
                determinant = _det(dix, diy, djx, djy)
                if abs(determinant) <= EPS:
                    if dix * djx + diy * djy > 0.0:
                        continue
                    q = (0.5 * (pix + pjx), 0.5 * (piy + pjy))
                else:
                    s = _det(djx, djy, pix - pjx, piy - pjy) / determinant
                    q = (pix + s * dix, piy + s * diy)
                ex, ey = djx - dix, djy - diy
                inv = 1.0 / math.sqrt(ex * ex + ey * ey)
                proj.append((q[0], q[1], ex * inv, ey * inv))
            fail, new = _ref_lp2(proj, radius, (-diy, dix), True)
            if fail >= len(proj):
                res = new
            distance = _det(dix, diy, pix - res[0], piy - res[1])
    return res


def _ref_agent(
    pos, vel, rad, pref, vmax, i, *, neighbor_dist=10.0, max_neighbors=10, tau=5.0, dt=0.25, safety=None, visible=None, active=None
):
    """(new velocity, ORCA lines, LP2 fail index) of agent i of one episode."""
    n = len(pos)
    safety = np.zeros(n) if safety is None else safety
    visible = np.ones(n, bool) if visible is None else visible
    active = np.ones(n, bool) if active is None else active
    if not active[i]:
        return (0.0, 0.0), [], 0
    nbs = _ref_neighbors(pos, i, neighbor_dist, max_neighbors, visible & active)
    s = safety[i]
    lines = [_ref_line(pos[i], vel[i], rad[i] + s, pos[j], vel[j], rad[j] + s, tau, dt, i, j) for j in nbs]
    fail, res = _ref_lp2(lines, vmax[i], (pref[i, 0], pref[i, 1]), False)
    if fail < len(lines):
        res = _ref_lp3(lines, fail, vmax[i], res)
    return res, lines, fail


# ------------------------------------------------------------------------ helpers


def _random_episode(rng: np.random.Generator, n: int, half: float = 1.5):
    pos = rng.uniform(-half, half, (n, 2))
    vel = rng.normal(0.0, 0.7, (n, 2))
    rad = rng.uniform(0.2, 0.4, n)
    pref = rng.normal(0.0, 1.0, (n, 2))
    vmax = rng.uniform(0.5, 1.5, n)
    return pos, vel, rad, pref, vmax


def _violation(lines: list[Line], v) -> np.ndarray:
    """Penetration det(d, p - v) of v into each line's forbidden side (> 0 violates)."""
    arr = np.asarray(lines, dtype=np.float64).reshape(-1, 4)
    v = np.asarray(v, dtype=np.float64)
    return arr[:, 2] * (arr[:, 1] - v[..., 1, None]) - arr[:, 3] * (arr[:, 0] - v[..., 0, None])


def _lp2_candidates(lines: list[Line], radius: float, opt: np.ndarray) -> np.ndarray:
    """Every point that can be the closest point to opt in (half-planes ∩ disk)."""
    cands = [opt]
    n = np.linalg.norm(opt)
    if n > 0:
        cands.append(opt / n * radius)
    for px, py, dx, dy in lines:
        p, d = np.array([px, py]), np.array([dx, dy])
        cands.append(p + np.dot(opt - p, d) * d)
        b = np.dot(p, d)
        disc = b * b - (np.dot(p, p) - radius * radius)
        if disc >= 0:
            for t in (-b - math.sqrt(disc), -b + math.sqrt(disc)):
                cands.append(p + t * d)
    for a in range(len(lines)):
        for b_ in range(a + 1, len(lines)):
            pa, da = np.array(lines[a][:2]), np.array(lines[a][2:])
            pb, db = np.array(lines[b_][:2]), np.array(lines[b_][2:])
            den = _det(da[0], da[1], db[0], db[1])
            if abs(den) > 1e-12:
                t = _det(db[0], db[1], *(pa - pb)) / den
                cands.append(pa + t * da)
    return np.array(cands)


def _polar_grid(radius: float, n_r: int = 120, n_t: int = 360) -> np.ndarray:
    r = np.linspace(0.0, radius, n_r)
    t = np.linspace(0.0, 2 * np.pi, n_t, endpoint=False)
    return np.stack([np.outer(r, np.cos(t)).ravel(), np.outer(r, np.sin(t)).ravel()], axis=-1)


def _goal_pref(pos: np.ndarray, goals: np.ndarray, v_pref: float, dt: float) -> np.ndarray:
    to_goal = goals - pos
    dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
    speed = np.minimum(v_pref, dist / dt)
    return np.where(dist > 1e-9, to_goal / np.maximum(dist, 1e-12) * speed, 0.0)


def _pair_gaps(pos: np.ndarray, rad: np.ndarray, active: np.ndarray) -> np.ndarray:
    """(..., A, A) centre distance minus r_i + r_j; +inf on the diagonal and inactive pairs."""
    d = np.linalg.norm(pos[..., :, None, :] - pos[..., None, :, :], axis=-1)
    gap = d - (rad[..., :, None] + rad[..., None, :])
    n = pos.shape[-2]
    mask = active[..., :, None] & active[..., None, :] & ~np.eye(n, dtype=bool)
    return np.where(mask, gap, np.inf)


# -------------------------------------------------------------------------- tests


def test_no_neighbours_takes_clipped_preferred_velocity() -> None:
    pos = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, -30.0]])  # all beyond neighbor_dist
    vel = np.zeros((3, 2))
    pref = np.array([[0.3, -0.4], [3.0, 4.0], [0.0, 0.0]])
    out = orca_velocities(pos, vel, np.full(3, 0.3), pref, np.ones(3))
    np.testing.assert_array_equal(out[0], pref[0])  # inside the speed disk: exact
    np.testing.assert_allclose(out[1], [0.6, 0.8], rtol=0, atol=1e-15)  # radial projection
    np.testing.assert_array_equal(out[2], [0.0, 0.0])
    # A single agent and max_neighbors = 0 behave the same.
    np.testing.assert_array_equal(orca_velocities(pos[:1], vel[:1], [0.3], pref[:1], [1.0]), pref[:1])
    close = np.array([[0.0, 0.0], [0.5, 0.0]])
    out0 = orca_velocities(close, np.zeros((2, 2)), [0.3, 0.3], [[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0], max_neighbors=0)
    np.testing.assert_array_equal(out0, [[1.0, 0.0], [-1.0, 0.0]])


def _run_head_on(safety: float = 0.0, steps: int = 40, walking: bool = True):
    """Two agents swapping (−2, 0) ↔ (2, 0); ``walking``: they start at their preferred velocity."""
    dt = 0.25
    pos = np.array([[-2.0, 0.0], [2.0, 0.0]])
    goals = pos[::-1].copy()
    vel = _goal_pref(pos, goals, 1.0, dt) if walking else np.zeros((2, 2))
    rad = np.array([0.3, 0.3])
    min_dist, max_lat = np.inf, 0.0
    for _ in range(steps):
        pref = _goal_pref(pos, goals, 1.0, dt)
        vel = orca_velocities(pos, vel, rad, pref, np.ones(2), dt=dt, safety_space=np.full(2, safety))
        pos = pos + vel * dt
        min_dist = min(min_dist, float(np.linalg.norm(pos[0] - pos[1])))
        max_lat = max(max_lat, float(np.abs(pos[:, 1]).max()))
    return pos, goals, min_dist, max_lat


def test_head_on_pass_without_overlap() -> None:
    pos, goals, min_dist, max_lat = _run_head_on()
    assert min_dist >= 0.6 - 1e-3
    assert max_lat > 0.05  # they side-step (both to their right) rather than stop
    np.testing.assert_allclose(pos, goals, atol=0.1)  # and then reach their goals


def test_head_on_from_rest_is_the_known_symmetric_deadlock() -> None:
    # From rest, the relative velocity 0 lies behind the cut-off circle, so both ORCA lines
    # are perpendicular to the x-axis: a perfectly symmetric pair slows down without ever
    # turning (RVO2 does the same). They must still never overlap.
    pos, _, min_dist, max_lat = _run_head_on(walking=False)
    assert max_lat == 0.0
    assert min_dist >= 0.6 - 1e-3
    assert np.all(np.abs(pos[:, 0]) > 0.3)


def test_safety_space_keeps_larger_clearance() -> None:
    _, _, d0, _ = _run_head_on(0.0)
    _, _, d1, _ = _run_head_on(0.2)
    assert d1 >= 0.6 + 0.4 - 1e-3
    assert d1 > d0 + 0.3


def test_safety_space_equals_padded_radii() -> None:
    rng = np.random.default_rng(11)
    for _ in range(30):
        pos, vel, rad, pref, vmax = _random_episode(rng, 5)
        safety = rng.uniform(0.0, 0.3, 5)
        out = orca_velocities(pos, vel, rad, pref, vmax, safety_space=safety)
        for i in range(5):
            # Agent i's own simulator sees every radius padded by its safety space.
            own = orca_velocities(pos, vel, rad + safety[i], pref, vmax)
            np.testing.assert_array_equal(out[i], own[i])


def test_random_crowds_do_not_collide() -> None:
    rng = np.random.default_rng(2024)
    n_eps, a_max, dt, half = 200, 10, 0.25, 4.0
    pos = np.zeros((n_eps, a_max, 2))
    goals = np.zeros((n_eps, a_max, 2))
    rad = np.full((n_eps, a_max), 0.3)
    active = np.zeros((n_eps, a_max), dtype=bool)
    for e in range(n_eps):
        n = int(rng.integers(6, a_max + 1))
        active[e, :n] = True
        rad[e, :n] = rng.uniform(0.2, 0.4, n)
        for pts in (pos, goals):
            placed = 0
            while placed < n:  # rejection sampling: no initial overlap (goals too)
                p = rng.uniform(-half, half, 2)
                if all(np.linalg.norm(p - pts[e, q]) > rad[e, placed] + rad[e, q] + 0.05 for q in range(placed)):
                    pts[e, placed] = p
                    placed += 1
    vel = np.zeros_like(pos)
    vmax = np.ones((n_eps, a_max))
    worst = np.inf
    for _ in range(100):
        pref = _goal_pref(pos, goals, 1.0, dt)
        vel = orca_velocities(pos, vel, rad, pref, vmax, dt=dt, active=active)
        assert np.all(np.linalg.norm(vel, axis=-1) <= vmax + 1e-9)
        assert np.all(vel[~active] == 0.0)
        pos = pos + vel * dt
        worst = min(worst, float(_pair_gaps(pos, rad, active).min()))
    assert worst >= -0.01, worst
    # Most agents should have made progress toward their goals (not a frozen crowd).
    reached = np.linalg.norm(pos - goals, axis=-1)[active] < 0.5
    assert reached.mean() > 0.8


def test_speed_never_exceeds_max() -> None:
    rng = np.random.default_rng(5)
    pos = rng.uniform(-1.0, 1.0, (500, 6, 2))  # dense, often overlapping: LP3 is exercised
    vel = rng.normal(0.0, 2.0, (500, 6, 2))
    pref = rng.normal(0.0, 3.0, (500, 6, 2))
    vmax = rng.uniform(0.0, 2.0, (500, 6))
    out = orca_velocities(pos, vel, rng.uniform(0.1, 0.5, (500, 6)), pref, vmax)
    assert np.all(np.isfinite(out))
    assert np.all(np.linalg.norm(out, axis=-1) <= vmax + 1e-9)


def test_matches_reference_port() -> None:
    rng = np.random.default_rng(7)
    n_lp3 = 0
    for trial in range(300):
        n = int(rng.integers(2, 9))
        pos, vel, rad, pref, vmax = _random_episode(rng, n, half=float(rng.uniform(0.8, 4.0)))
        kw = dict(
            neighbor_dist=float(rng.uniform(1.0, 6.0)),
            max_neighbors=int(rng.integers(1, 6)),
            time_horizon=float(rng.uniform(1.0, 6.0)),
            dt=float(rng.uniform(0.1, 0.5)),
        )
        safety = rng.uniform(0.0, 0.1, n) if trial % 3 == 0 else None
        visible = rng.random(n) < 0.8 if trial % 4 == 0 else None
        active = rng.random(n) < 0.85 if trial % 5 == 0 else None
        out = orca_velocities(pos, vel, rad, pref, vmax, safety_space=safety, visible=visible, active=active, **kw)
        for i in range(n):
            ref, lines, fail = _ref_agent(
                pos,
                vel,
                rad,
                pref,
                vmax,
                i,
                neighbor_dist=kw["neighbor_dist"],
                max_neighbors=kw["max_neighbors"],
                tau=kw["time_horizon"],
                dt=kw["dt"],
                safety=safety,
                visible=visible,
                active=active,
            )
            n_lp3 += fail < len(lines)
            np.testing.assert_allclose(out[i], ref, rtol=0, atol=1e-10)
    assert n_lp3 > 50  # the 3-D fallback was exercised


def test_lp2_optimum_against_enumeration_and_lp3_against_grid() -> None:
    rng = np.random.default_rng(3)
    n_feasible = n_infeasible = 0
    grid_cache: dict[float, np.ndarray] = {}
    for _ in range(400):
        n = int(rng.integers(3, 7))  # 2-5 neighbours of agent 0
        pos, vel, rad, pref, vmax = _random_episode(rng, n, half=float(rng.uniform(0.7, 2.5)))
        out = orca_velocities(pos, vel, rad, pref, vmax)[0]
        _, lines, _ = _ref_agent(pos, vel, rad, pref, vmax, 0)
        radius = float(vmax[0])
        cands = _lp2_candidates(lines, radius, pref[0])
        ok = (np.max(_violation(lines, cands), axis=-1) <= 1e-9) & (np.sum(cands**2, axis=-1) <= radius**2 + 1e-9)
        assert np.linalg.norm(out) <= radius + 1e-9
        if ok.any():
            n_feasible += 1
            best = np.min(np.linalg.norm(cands[ok] - pref[0], axis=-1))
            assert np.max(_violation(lines, out)) <= 1e-6
            assert abs(np.linalg.norm(out - pref[0]) - best) <= 1e-6
        else:
            n_infeasible += 1
            grid = grid_cache.setdefault(radius, _polar_grid(radius))
            grid_val = np.max(_violation(lines, grid), axis=-1)
            # LP3 is the exact minimiser of the largest penetration over the disk.
            assert np.max(_violation(lines, out)) <= grid_val.min() + 1e-9
    assert n_feasible > 100 and n_infeasible > 30, (n_feasible, n_infeasible)


def test_batched_equals_one_at_a_time() -> None:
    rng = np.random.default_rng(9)
    b, a = 7, 5
    pos = rng.uniform(-2.0, 2.0, (b, a, 2))
    vel = rng.normal(0.0, 0.8, (b, a, 2))
    rad = rng.uniform(0.2, 0.4, (b, a))
    pref = rng.normal(0.0, 1.0, (b, a, 2))
    vmax = rng.uniform(0.5, 1.5, (b, a))
    safety = rng.uniform(0.0, 0.1, (b, a))
    visible = rng.random((b, a)) < 0.8
    active = rng.random((b, a)) < 0.9
    kw = dict(safety_space=safety, visible=visible, active=active)
    batched = orca_velocities(pos, vel, rad, pref, vmax, **kw)
    assert batched.shape == (b, a, 2) and batched.dtype == np.float64
    for e in range(b):
        single = orca_velocities(pos[e], vel[e], rad[e], pref[e], vmax[e], safety_space=safety[e], visible=visible[e], active=active[e])
        assert np.array_equal(batched[e], single)
    # Extra leading dims and non-contiguous inputs agree exactly.
    args4 = [x.reshape(1, b, *x.shape[1:]) for x in (pos, vel, rad, pref, vmax)]
    kw4 = {k: v.reshape(1, b, a) for k, v in kw.items()}
    assert np.array_equal(orca_velocities(*args4, **kw4)[0], batched)
    fortran = [np.asfortranarray(x) for x in (pos, vel, rad, pref, vmax)]
    assert np.array_equal(orca_velocities(*fortran, **kw), batched)


def test_agent_output_independent_of_others_preferences() -> None:
    rng = np.random.default_rng(10)
    pos, vel, rad, pref, vmax = _random_episode(rng, 6)
    base = orca_velocities(pos, vel, rad, pref, vmax)
    for j in range(6):
        pref2 = pref.copy()
        pref2[j] = rng.normal(0.0, 2.0, 2)
        vmax2 = vmax.copy()
        vmax2[j] = 0.1
        out = orca_velocities(pos, vel, rad, pref2, vmax2)
        others = np.arange(6) != j
        assert np.array_equal(out[others], base[others])


def test_invisible_agent_ignored_by_others_but_avoids_them() -> None:
    rng = np.random.default_rng(12)
    for _ in range(20):
        pos, vel, rad, pref, vmax = _random_episode(rng, 5)
        visible = np.array([False, True, True, True, True])  # agent 0 is an invisible robot
        out = orca_velocities(pos, vel, rad, pref, vmax, visible=visible)
        without = orca_velocities(pos[1:], vel[1:], rad[1:], pref[1:], vmax[1:])
        assert np.array_equal(out[1:], without)
        # The robot's own result does not depend on whether others can see it.
        assert np.array_equal(out[0], orca_velocities(pos, vel, rad, pref, vmax)[0])
    # Head-on: the invisible robot still deviates, the human walks straight through its path.
    pos = np.array([[-1.0, 0.0], [1.0, 0.0]])
    vel = np.array([[1.0, 0.0], [-1.0, 0.0]])
    out = orca_velocities(pos, vel, [0.3, 0.3], vel, [1.0, 1.0], visible=[False, True])
    np.testing.assert_array_equal(out[1], vel[1])
    assert abs(out[0, 1]) > 0.1


def test_inactive_agent_is_zero_and_ignored() -> None:
    rng = np.random.default_rng(13)
    for _ in range(20):
        pos, vel, rad, pref, vmax = _random_episode(rng, 6)
        active = np.array([True, True, False, True, True, False])
        out = orca_velocities(pos, vel, rad, pref, vmax, active=active)
        assert np.array_equal(out[~active], np.zeros((2, 2)))
        sub = orca_velocities(pos[active], vel[active], rad[active], pref[active], vmax[active])
        assert np.array_equal(out[active], sub)


def test_overlapping_agents_separate_and_degenerate_inputs_are_finite() -> None:
    # Overlapping (the dt-cut-off branch): after one step the gap grows.
    pos = np.array([[0.0, 0.0], [0.4, 0.1]])
    vel = np.zeros((2, 2))
    out = orca_velocities(pos, vel, [0.3, 0.3], np.zeros((2, 2)), [1.0, 1.0])
    new = pos + 0.25 * out
    assert np.linalg.norm(new[0] - new[1]) > np.linalg.norm(pos[0] - pos[1])
    # Coincident centres with equal velocities (w = 0 where RVO2 would divide by zero).
    same = orca_velocities(np.zeros((2, 2)), np.zeros((2, 2)), [0.3, 0.3], np.zeros((2, 2)), [1.0, 1.0])
    assert np.all(np.isfinite(same)) and same[0, 0] == -same[1, 0] != 0.0
    # Empty batches.
    assert orca_velocities(np.zeros((0, 4, 2)), np.zeros((0, 4, 2)), np.zeros((0, 4)), np.zeros((0, 4, 2)), np.zeros((0, 4))).shape == (
        0,
        4,
        2,
    )
    assert orca_velocities(np.zeros((3, 0, 2)), np.zeros((3, 0, 2)), np.zeros((3, 0)), np.zeros((3, 0, 2)), np.zeros((3, 0))).shape == (
        3,
        0,
        2,
    )


def test_neighbour_limit_and_range() -> None:
    # Agent 0 sees only its closest neighbour with max_neighbors=1, none beyond neighbor_dist.
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.5]])
    vel = np.array([[0.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])
    pref = np.array([[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    one = orca_velocities(pos, vel, [0.3] * 3, pref, [1.5] * 3, max_neighbors=1)
    only1 = orca_velocities(pos[:2], vel[:2], [0.3] * 2, pref[:2], [1.5] * 2)
    np.testing.assert_array_equal(one[0], only1[0])
    # Range is strict: exactly neighbor_dist away is not a neighbour.
    out = orca_velocities(pos[:2], vel[:2], [0.3] * 2, pref[:2], [1.5] * 2, neighbor_dist=1.0)
    np.testing.assert_array_equal(out, np.array([[1.0, 1.0], [-1.0, 0.0]]))


def test_broadcast_scalars_and_validation() -> None:
    pos = np.array([[0.0, 0.0], [1.0, 0.0]])
    vel = np.zeros((2, 2))
    pref = np.array([[1.0, 0.0], [-1.0, 0.0]])
    a = orca_velocities(pos, vel, 0.3, pref, 1.0, safety_space=0.05, visible=True, active=True)
    b = orca_velocities(pos, vel, [0.3, 0.3], pref, [1.0, 1.0], safety_space=[0.05, 0.05])
    assert np.array_equal(a, b)
    with pytest.raises(ValueError):
        orca_velocities(np.zeros((2, 3)), vel, 0.3, pref, 1.0)
    with pytest.raises(ValueError):
        orca_velocities(pos, np.zeros((3, 2)), 0.3, pref, 1.0)
    with pytest.raises(ValueError):
        orca_velocities(pos, vel, [0.3, 0.3, 0.3], pref, 1.0)
    with pytest.raises(ValueError):
        orca_velocities(pos, vel, 0.3, pref, 1.0, dt=0.0)
    with pytest.raises(ValueError):
        orca_velocities(pos, vel, 0.3, pref, 1.0, max_neighbors=-1)
