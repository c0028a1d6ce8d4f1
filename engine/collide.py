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

# A clip vertex's feature id packs four 3-bit edge numbers: the (in, out) edges of box 1 and of
# box 2 that the vertex came from. Equal ids mean the same feature across steps.
IN1_SHIFT, OUT1_SHIFT, IN2_SHIFT, OUT2_SHIFT = 0, 3, 6, 9
EDGE_MASK = 7

# What collide_boxes_rotated returns for a separated pair.
NO_CONTACT = (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, 0)


@numba.njit(cache=True)
def feature_id(in1, out1, in2, out2):
    return (in1 << IN1_SHIFT) | (out1 << OUT1_SHIFT) | (in2 << IN2_SHIFT) | (out2 << OUT2_SHIFT)


@numba.njit(cache=True)
def _set_edge(feature, shift, edge):
    return (feature & ~(EDGE_MASK << shift)) | (edge << shift)


@numba.njit(cache=True)
def _edge(feature, shift):
    return (feature >> shift) & EDGE_MASK


@numba.njit(cache=True)
def flip_feature(f):
    """Swap the roles of the two boxes (when the reference face belongs to box B)."""
    return feature_id(_edge(f, IN2_SHIFT), _edge(f, OUT2_SHIFT), _edge(f, IN1_SHIFT), _edge(f, OUT1_SHIFT))


@numba.njit(cache=True)
def _incident_edge(px, py, c, s, hx, hy, nx, ny):
    """The edge of a box (centre p, rotation (c, s), half-extents h) most anti-parallel to n.

    Returns its two world-space end points with their features: (x0, y0, f0, x1, y1, f1).
    """
    # The reference normal in the box's own frame, pointing into the box.
    lx = -(c * nx + s * ny)
    ly = -(-s * nx + c * ny)
    if abs(lx) > abs(ly):
        if lx >= 0.0:
            ax, ay, fa = hx, -hy, feature_id(NO_EDGE, NO_EDGE, EDGE3, EDGE4)
            bx, by, fb = hx, hy, feature_id(NO_EDGE, NO_EDGE, EDGE4, EDGE1)
        else:
            ax, ay, fa = -hx, hy, feature_id(NO_EDGE, NO_EDGE, EDGE1, EDGE2)
            bx, by, fb = -hx, -hy, feature_id(NO_EDGE, NO_EDGE, EDGE2, EDGE3)
    else:
        if ly >= 0.0:
            ax, ay, fa = hx, hy, feature_id(NO_EDGE, NO_EDGE, EDGE4, EDGE1)
            bx, by, fb = -hx, hy, feature_id(NO_EDGE, NO_EDGE, EDGE1, EDGE2)
        else:
            ax, ay, fa = -hx, -hy, feature_id(NO_EDGE, NO_EDGE, EDGE2, EDGE3)
            bx, by, fb = hx, -hy, feature_id(NO_EDGE, NO_EDGE, EDGE3, EDGE4)
    return (px + (c * ax - s * ay), py + (s * ax + c * ay), fa,
            px + (c * bx - s * by), py + (s * bx + c * by), fb)


@numba.njit(cache=True)
def _clip(x0, y0, f0, x1, y1, f1, nx, ny, offset, clip_edge):
    """Keep the part of segment (v0, v1) behind the plane n.x <= offset.

    Returns (count, x0, y0, f0, x1, y1, f1); a point made by the cut takes the feature of the
    vertex it replaces, with the clipping edge recorded in it.
    """
    d0 = nx * x0 + ny * y0 - offset
    d1 = nx * x1 + ny * y1 - offset
    count = 0
    ox0 = oy0 = ox1 = oy1 = 0.0
    of0 = of1 = 0
    if d0 <= 0.0:
        ox0, oy0, of0 = x0, y0, f0
        count = 1
    if d1 <= 0.0:
        if count == 0:
            ox0, oy0, of0 = x1, y1, f1
        else:
            ox1, oy1, of1 = x1, y1, f1
        count += 1
    if d0 * d1 < 0.0:
        t = d0 / (d0 - d1)
        cx = x0 + t * (x1 - x0)
        cy = y0 + t * (y1 - y0)
        if d0 > 0.0:
            cf = _set_edge(_set_edge(f0, IN1_SHIFT, clip_edge), IN2_SHIFT, NO_EDGE)
        else:
            cf = _set_edge(_set_edge(f1, OUT1_SHIFT, clip_edge), OUT2_SHIFT, NO_EDGE)
        if count == 0:
            ox0, oy0, of0 = cx, cy, cf
        else:
            ox1, oy1, of1 = cx, cy, cf
        count += 1
    return count, ox0, oy0, of0, ox1, oy1, of1


@numba.njit(cache=True)
def _reference_face(px, py, c, s, hx, hy, fnx, fny, along_x):
    """The reference face of a box (centre p, rotation (c, s), half-extents h) whose outward
    normal fn is the box's x axis (along_x) or y axis: the face's offset along fn, the side
    normal, the offsets of the two side planes, and the edges those planes belong to."""
    if along_x:
        front = px * fnx + py * fny + hx
        snx, sny = -s, c
        side = px * snx + py * sny
        return front, snx, sny, -side + hy, side + hy, EDGE3, EDGE1
    front = px * fnx + py * fny + hy
    snx, sny = c, s
    side = px * snx + py * sny
    return front, snx, sny, -side + hx, side + hx, EDGE2, EDGE4


@numba.njit(cache=True)
def collide_boxes_rotated(pax, pay, ca, sa, hax, hay, pbx, pby, cb, sb, hbx, hby, margin):
    """Contacts between box A and box B. The normal points from A to B.

    Points up to `margin` apart count as contacts (speculative contacts, positive separation);
    Box2D-Lite's margin is 0: touching or penetrating only.

    p: centres, (c, s): cosine and sine of each rotation, h: half-extents. Returns (count, nx, ny, x0, y0, sep0, feature0,
    x1, y1, sep1, feature1); only the first `count` (0, 1 or 2) points are meaningful.
    Scalars in and out: no arrays, so no allocation or reference counting per pair.
    """
    dpx = pbx - pax
    dpy = pby - pay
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

    face_ax = abs(dax) - hax - (c11 * hbx + c12 * hby)
    face_ay = abs(day) - hay - (c21 * hbx + c22 * hby)
    if face_ax > margin or face_ay > margin:
        return NO_CONTACT
    face_bx = abs(dbx) - (c11 * hax + c21 * hay) - hbx
    face_by = abs(dby) - (c12 * hax + c22 * hay) - hby
    if face_bx > margin or face_by > margin:
        return NO_CONTACT

    # Axes in the order A.x, A.y, B.x, B.y; 0..3.
    axis = 0
    separation = face_ax
    nx, ny = (ca, sa) if dax > 0.0 else (-ca, -sa)
    if face_ay > RELATIVE_TOL * separation + ABSOLUTE_TOL * hay:
        axis = 1
        separation = face_ay
        nx, ny = (-sa, ca) if day > 0.0 else (sa, -ca)
    if face_bx > RELATIVE_TOL * separation + ABSOLUTE_TOL * hbx:
        axis = 2
        separation = face_bx
        nx, ny = (cb, sb) if dbx > 0.0 else (-cb, -sb)
    if face_by > RELATIVE_TOL * separation + ABSOLUTE_TOL * hby:
        axis = 3
        separation = face_by
        nx, ny = (-sb, cb) if dby > 0.0 else (sb, -cb)

    # The reference face belongs to A for axes 0-1 (its outward normal is n) and to B for
    # axes 2-3 (outward normal -n); the incident edge comes from the other box.
    flip = axis >= 2
    box_a, box_b = (pax, pay, ca, sa, hax, hay), (pbx, pby, cb, sb, hbx, hby)
    reference, incident = (box_b, box_a) if flip else (box_a, box_b)
    fnx, fny = (-nx, -ny) if flip else (nx, ny)
    front, snx, sny, neg_side, pos_side, neg_edge, pos_edge = _reference_face(*reference, fnx, fny, axis % 2 == 0)
    x0, y0, f0, x1, y1, f1 = _incident_edge(*incident, fnx, fny)

    # Clip the incident edge against the two side planes of the reference face.
    count, x0, y0, f0, x1, y1, f1 = _clip(x0, y0, f0, x1, y1, f1, -snx, -sny, neg_side, neg_edge)
    if count < 2:
        return NO_CONTACT
    count, x0, y0, f0, x1, y1, f1 = _clip(x0, y0, f0, x1, y1, f1, snx, sny, pos_side, pos_edge)
    if count < 2:
        return NO_CONTACT

    # Keep the points below the reference face, slid onto it.
    sep0 = fnx * x0 + fny * y0 - front
    sep1 = fnx * x1 + fny * y1 - front
    f0 = flip_feature(f0) if flip else f0
    f1 = flip_feature(f1) if flip else f1
    c0 = (x0 - sep0 * fnx, y0 - sep0 * fny, sep0, f0)
    c1 = (x1 - sep1 * fnx, y1 - sep1 * fny, sep1, f1)
    if sep0 <= margin and sep1 <= margin:
        return (2, nx, ny) + c0 + c1
    if sep0 <= margin:
        return (1, nx, ny) + c0 + c0
    if sep1 <= margin:
        return (1, nx, ny) + c1 + c1
    return NO_CONTACT
