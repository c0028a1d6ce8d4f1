"""Box-box narrow phase: separating axes, reference face, incident edge clipping.

A contact point carries a feature id: the four edges (two of each box) that produced it.
Arbiters match contacts across steps by this id to warm start them.
"""
import numba
import numpy as np

NO_EDGE, EDGE1, EDGE2, EDGE3, EDGE4 = 0, 1, 2, 3, 4

# Reference-face hysteresis: a later axis replaces the best one only if it is clearly
# better, so the face (and with it the feature ids) does not flicker between steps.
RELATIVE_TOL = 0.95
ABSOLUTE_TOL = 0.01

# Slots of the per-vertex edge record: (in-edge, out-edge) of box 1, then of box 2.
IN1, OUT1, IN2, OUT2 = 0, 1, 2, 3


@numba.njit(cache=True)
def encode_feature(edges):
    """Pack four edge numbers (0..4) into one integer; equal ids mean the same feature."""
    return edges[IN1] + 8 * edges[OUT1] + 64 * edges[IN2] + 512 * edges[OUT2]


@numba.njit(cache=True)
def _incident_edge(vx, vy, edges, hx, hy, px, py, c, s, nx, ny):
    """The edge of a box (half-extents h, centre p, rotation (c, s)) most anti-parallel to n.

    Writes its two world-space end points into vx, vy and their box-2 edge ids into edges.
    """
    # The reference normal in the box's own frame, pointing into the box.
    lx = -(c * nx + s * ny)
    ly = -(-s * nx + c * ny)
    if abs(lx) > abs(ly):
        if lx >= 0.0:
            ax, ay, a_in, a_out = hx, -hy, EDGE3, EDGE4
            bx, by, b_in, b_out = hx, hy, EDGE4, EDGE1
        else:
            ax, ay, a_in, a_out = -hx, hy, EDGE1, EDGE2
            bx, by, b_in, b_out = -hx, -hy, EDGE2, EDGE3
    else:
        if ly >= 0.0:
            ax, ay, a_in, a_out = hx, hy, EDGE4, EDGE1
            bx, by, b_in, b_out = -hx, hy, EDGE1, EDGE2
        else:
            ax, ay, a_in, a_out = -hx, -hy, EDGE2, EDGE3
            bx, by, b_in, b_out = hx, -hy, EDGE3, EDGE4
    vx[0] = px + (c * ax - s * ay)
    vy[0] = py + (s * ax + c * ay)
    vx[1] = px + (c * bx - s * by)
    vy[1] = py + (s * bx + c * by)
    edges[0, :] = NO_EDGE
    edges[1, :] = NO_EDGE
    edges[0, IN2] = a_in
    edges[0, OUT2] = a_out
    edges[1, IN2] = b_in
    edges[1, OUT2] = b_out


@numba.njit(cache=True)
def _clip(out_x, out_y, out_edges, in_x, in_y, in_edges, nx, ny, offset, clip_edge):
    """Keep the part of a segment behind the plane n.x <= offset; returns the point count."""
    count = 0
    d0 = nx * in_x[0] + ny * in_y[0] - offset
    d1 = nx * in_x[1] + ny * in_y[1] - offset
    if d0 <= 0.0:
        out_x[count] = in_x[0]
        out_y[count] = in_y[0]
        out_edges[count, :] = in_edges[0, :]
        count += 1
    if d1 <= 0.0:
        out_x[count] = in_x[1]
        out_y[count] = in_y[1]
        out_edges[count, :] = in_edges[1, :]
        count += 1
    if d0 * d1 < 0.0:
        t = d0 / (d0 - d1)
        out_x[count] = in_x[0] + t * (in_x[1] - in_x[0])
        out_y[count] = in_y[0] + t * (in_y[1] - in_y[0])
        if d0 > 0.0:
            out_edges[count, :] = in_edges[0, :]
            out_edges[count, IN1] = clip_edge
            out_edges[count, IN2] = NO_EDGE
        else:
            out_edges[count, :] = in_edges[1, :]
            out_edges[count, OUT1] = clip_edge
            out_edges[count, OUT2] = NO_EDGE
        count += 1
    return count


@numba.njit(cache=True)
def collide_boxes(pa, angle_a, ha, pb, angle_b, hb, margin, out_pos, out_sep, out_feature, out_normal):
    """Contacts between box A and box B (0, 1 or 2). The normal points from A to B.

    pa, pb: centres; ha, hb: half-extents. Points up to `margin` apart count as contacts
    (speculative contacts, positive separation); Box2D-Lite's margin is 0. Fills out_pos (2, 2),
    out_sep (2,), out_feature (2,) and out_normal (2,) and returns the number of contacts.
    """
    ca, sa = np.cos(angle_a), np.sin(angle_a)
    cb, sb = np.cos(angle_b), np.sin(angle_b)
    dpx = pb[0] - pa[0]
    dpy = pb[1] - pa[1]
    # Centre offset in each box's frame.
    dax = ca * dpx + sa * dpy
    day = -sa * dpx + ca * dpy
    dbx = cb * dpx + sb * dpy
    dby = -sb * dpx + cb * dpy
    # C = RotA^T RotB, elementwise absolute value.
    c11 = abs(ca * cb + sa * sb)
    c12 = abs(-ca * sb + sa * cb)
    c21 = abs(-sa * cb + ca * sb)
    c22 = abs(sa * sb + ca * cb)

    face_ax = abs(dax) - ha[0] - (c11 * hb[0] + c12 * hb[1])
    face_ay = abs(day) - ha[1] - (c21 * hb[0] + c22 * hb[1])
    if face_ax > margin or face_ay > margin:
        return 0
    face_bx = abs(dbx) - (c11 * ha[0] + c21 * ha[1]) - hb[0]
    face_by = abs(dby) - (c12 * ha[0] + c22 * ha[1]) - hb[1]
    if face_bx > margin or face_by > margin:
        return 0

    # Axes in the order A.x, A.y, B.x, B.y; 0..3.
    axis = 0
    separation = face_ax
    nx, ny = (ca, sa) if dax > 0.0 else (-ca, -sa)
    if face_ay > RELATIVE_TOL * separation + ABSOLUTE_TOL * ha[1]:
        axis = 1
        separation = face_ay
        nx, ny = (-sa, ca) if day > 0.0 else (sa, -ca)
    if face_bx > RELATIVE_TOL * separation + ABSOLUTE_TOL * hb[0]:
        axis = 2
        separation = face_bx
        nx, ny = (cb, sb) if dbx > 0.0 else (-cb, -sb)
    if face_by > RELATIVE_TOL * separation + ABSOLUTE_TOL * hb[1]:
        axis = 3
        separation = face_by
        nx, ny = (-sb, cb) if dby > 0.0 else (sb, -cb)

    inc_x = np.empty(2)
    inc_y = np.empty(2)
    inc_edges = np.empty((2, 4), dtype=np.int64)
    # The reference face's outward normal, its offset, and its two side planes.
    if axis == 0 or axis == 1:
        fnx, fny = nx, ny
        if axis == 0:
            front = pa[0] * fnx + pa[1] * fny + ha[0]
            snx, sny = -sa, ca
            side = pa[0] * snx + pa[1] * sny
            neg_side, pos_side = -side + ha[1], side + ha[1]
            neg_edge, pos_edge = EDGE3, EDGE1
        else:
            front = pa[0] * fnx + pa[1] * fny + ha[1]
            snx, sny = ca, sa
            side = pa[0] * snx + pa[1] * sny
            neg_side, pos_side = -side + ha[0], side + ha[0]
            neg_edge, pos_edge = EDGE2, EDGE4
        _incident_edge(inc_x, inc_y, inc_edges, hb[0], hb[1], pb[0], pb[1], cb, sb, fnx, fny)
    else:
        fnx, fny = -nx, -ny
        if axis == 2:
            front = pb[0] * fnx + pb[1] * fny + hb[0]
            snx, sny = -sb, cb
            side = pb[0] * snx + pb[1] * sny
            neg_side, pos_side = -side + hb[1], side + hb[1]
            neg_edge, pos_edge = EDGE3, EDGE1
        else:
            front = pb[0] * fnx + pb[1] * fny + hb[1]
            snx, sny = cb, sb
            side = pb[0] * snx + pb[1] * sny
            neg_side, pos_side = -side + hb[0], side + hb[0]
            neg_edge, pos_edge = EDGE2, EDGE4
        _incident_edge(inc_x, inc_y, inc_edges, ha[0], ha[1], pa[0], pa[1], ca, sa, fnx, fny)

    # Clip the incident edge against the two side planes of the reference face.
    x1 = np.empty(2)
    y1 = np.empty(2)
    e1 = np.empty((2, 4), dtype=np.int64)
    if _clip(x1, y1, e1, inc_x, inc_y, inc_edges, -snx, -sny, neg_side, neg_edge) < 2:
        return 0
    x2 = np.empty(2)
    y2 = np.empty(2)
    e2 = np.empty((2, 4), dtype=np.int64)
    if _clip(x2, y2, e2, x1, y1, e1, snx, sny, pos_side, pos_edge) < 2:
        return 0

    count = 0
    flip = axis >= 2
    for i in range(2):
        sep = fnx * x2[i] + fny * y2[i] - front
        if sep <= margin:
            out_sep[count] = sep
            # Slide the point onto the reference face.
            out_pos[count, 0] = x2[i] - sep * fnx
            out_pos[count, 1] = y2[i] - sep * fny
            if flip:
                e2[i, IN1], e2[i, IN2] = e2[i, IN2], e2[i, IN1]
                e2[i, OUT1], e2[i, OUT2] = e2[i, OUT2], e2[i, OUT1]
            out_feature[count] = encode_feature(e2[i])
            count += 1
    out_normal[0] = nx
    out_normal[1] = ny
    return count
