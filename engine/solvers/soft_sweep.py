"""soft-step's swept test for fast bodies, put back before their first overlap (docs/DESIGN.md, soft-step)."""
import numba
import numpy as np

BISECTIONS = 24  # halvings of the time interval that holds the first overlap
# The farthest a body may move in one step, in its half thicknesses, and still be swept: the
# sweep samples its path about once per half thickness against each body near it, so a blown-up
# state (bodies at millions of m/s) would keep one step sampling for hours; no body a scene can
# hold together moves so far (a 200 m/s bullet 5 cm thick moves about 130 of them).
MAX_SWEEP_TRAVEL = 4096.0


@numba.njit(cache=True)
def box_separation(p1x, p1y, a1, h1x, h1y, p2x, p2y, a2, h2x, h2y):
    """The separating-axis distance between two boxes: the largest gap over their four face
    axes (positive: apart, negative: overlapping by at least that much)."""
    c1, s1 = np.cos(a1), np.sin(a1)
    c2, s2 = np.cos(a2), np.sin(a2)
    dx, dy = p2x - p1x, p2y - p1y
    best = -np.inf
    for k in range(4):
        if k == 0:
            ux, uy = c1, s1
        elif k == 1:
            ux, uy = -s1, c1
        elif k == 2:
            ux, uy = c2, s2
        else:
            ux, uy = -s2, c2
        # Each box's half width along u: its half extents times |u . its axes|.
        r1 = h1x * abs(ux * c1 + uy * s1) + h1y * abs(-ux * s1 + uy * c1)
        r2 = h2x * abs(ux * c2 + uy * s2) + h2y * abs(-ux * s2 + uy * c2)
        best = max(best, abs(dx * ux + dy * uy) - r1 - r2)
    return best


@numba.njit(cache=True)
def _separation_at(t, f, o, pos0, angle0, pos, angle, half):
    """box_separation of body f at fraction t of its step's motion and body o at its end pose."""
    x = pos0[f, 0] + t * (pos[f, 0] - pos0[f, 0])
    y = pos0[f, 1] + t * (pos[f, 1] - pos0[f, 1])
    a = angle0[f] + t * (angle[f] - angle0[f])
    return box_separation(x, y, a, half[f, 0], half[f, 1], pos[o, 0], pos[o, 1], angle[o], half[o, 0], half[o, 1])


@numba.njit(cache=True)
def sweep_fast_bodies(pos0, angle0, pos, angle, half, inv_mass, body1, body2, count):
    """Put every fast body (moved farther than its half thickness this step, and not past
    MAX_SWEEP_TRAVEL of them) back at the last pose of its straight sweep before it overlaps a
    body it had no contact with (arbiters body1, body2, count). Returns how many bodies were
    put back."""
    n = pos.shape[0]
    touching = np.zeros(n, dtype=np.bool_)
    put_back = 0
    for f in range(n):
        if inv_mass[f] == 0.0:
            continue
        radius = np.hypot(half[f, 0], half[f, 1])
        thin = min(half[f, 0], half[f, 1])
        travel = np.hypot(pos[f, 0] - pos0[f, 0], pos[f, 1] - pos0[f, 1]) + abs(angle[f] - angle0[f]) * radius
        # Slow bodies need no sweep, and a blown-up one (too far, or NaN) gets none.
        if travel <= thin or not travel <= MAX_SWEEP_TRAVEL * thin:
            continue
        touching[:] = False
        for a in range(body1.shape[0]):
            if count[a] > 0:
                if body1[a] == f:
                    touching[body2[a]] = True
                elif body2[a] == f:
                    touching[body1[a]] = True
        # The box around the sweep, to skip bodies far from it.
        lo_x = min(pos0[f, 0], pos[f, 0]) - radius
        hi_x = max(pos0[f, 0], pos[f, 0]) + radius
        lo_y = min(pos0[f, 1], pos[f, 1]) - radius
        hi_y = max(pos0[f, 1], pos[f, 1]) + radius
        t_hit = 1.0
        for o in range(n):
            if o == f or touching[o]:
                continue
            r = np.hypot(half[o, 0], half[o, 1])
            if pos[o, 0] + r < lo_x or pos[o, 0] - r > hi_x or pos[o, 1] + r < lo_y or pos[o, 1] - r > hi_y:
                continue
            if _separation_at(0.0, f, o, pos0, angle0, pos, angle, half) <= 0.0:
                continue  # overlapping from the start: collide's business, not a tunnel
            # Samples no farther apart than half the two bodies' thinner sizes together, so a
            # crossing of the other body cannot fall between two samples.
            gap = 0.5 * (thin + min(half[o, 0], half[o, 1]))
            samples = int(travel / gap) + 1
            t_prev = 0.0
            for k in range(1, samples + 1):
                t = k / samples
                if t >= t_hit:
                    break
                if _separation_at(t, f, o, pos0, angle0, pos, angle, half) < 0.0:
                    lo, hi = t_prev, t
                    for _ in range(BISECTIONS):
                        mid = 0.5 * (lo + hi)
                        if _separation_at(mid, f, o, pos0, angle0, pos, angle, half) < 0.0:
                            hi = mid
                        else:
                            lo = mid
                    t_hit = min(t_hit, lo)
                    break
                t_prev = t
        if t_hit < 1.0:
            pos[f, 0] = pos0[f, 0] + t_hit * (pos[f, 0] - pos0[f, 0])
            pos[f, 1] = pos0[f, 1] + t_hit * (pos[f, 1] - pos0[f, 1])
            angle[f] = angle0[f] + t_hit * (angle[f] - angle0[f])
            put_back += 1
    return put_back
