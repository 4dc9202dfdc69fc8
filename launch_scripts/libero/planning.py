"""Grasp and carry planning on true geometry: where to put the fingers on an object, and how
high to carry it so that neither the hand nor the held object touches anything on the way.

Geometry of LIBERO's Panda hand relative to the grip site (measured, fingers open): each
finger spans 0.039-0.065 m from the site along the finger axis, 1.8-2.0 cm across, from 0.01
below the site to 0.045 above; the palm spans +-0.10 m along the finger axis, +-0.035 across,
from 0.028 m above.
"""

import numpy as np

from control import wrap_half_turn

MAX_PINCH = 0.07       # widest span the open fingers (~0.077) close on
FINGER_BELOW = 0.012   # the fingertips reach this far below the grip site
PALM_ABOVE = 0.028     # the palm between the fingers starts this far above the grip site
RIM_INSET = 0.016      # rim grasp: grip site this far inside the rim (fingers straddle the wall)
RIM_DEPTH = 0.017      # rim grasp: grip site this far below the rim (the palm clears it)
PINCH_DEPTH = 0.02     # pinch: grip site this far below the object's top

# Boxes in the hand's frame (u along the finger axis, v across, z up from the grip site).
_FINGERS = [((0.037, -0.014, -0.012), (0.067, 0.014, 0.047)),
            ((-0.067, -0.014, -0.012), (-0.037, 0.014, 0.047))]
_HAND = [((-0.105, -0.037, PALM_ABOVE), (0.105, 0.037, 0.20))]


def obstacle_rects(scene, skip, floor):
    """Oriented footprints (Scene.rects) of everything but the objects in `skip`, with the
    table (or floor) under all of it."""
    big = np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]])
    out = [(big, (floor - 0.05, floor))]
    for name in scene.names:
        if name not in skip:
            out.extend(scene.rects(name))
    return out


class Grasp:
    def __init__(self, point, angle, kind, clearance):
        self.point = np.asarray(point, float)
        self.angle = float(angle)
        self.kind = kind            # "pinch" (across the object) or "rim" (one wall)
        self.clearance = clearance  # metres from the hand to the nearest obstacle

    def __repr__(self):
        return (f"Grasp({self.kind}, point={np.round(self.point, 3).tolist()}, "
                f"angle={np.degrees(self.angle):.0f}deg, clearance={self.clearance:.3f})")


def _seg_dist(p, a, b):
    """Distances from points `p` [n,2] to segment a-b."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def polygon_gap(pa, pb):
    """Distance between two convex polygons (corners in order); 0 when they overlap."""
    for poly in (pa, pb):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        for n in normals:
            a, b = pa @ n, pb @ n
            if a.max() < b.min() or b.max() < a.min():
                break
        else:
            continue
        break
    else:
        return 0.0  # no separating axis
    best = np.inf
    for p, q in ((pa, pb), (pb, pa)):
        for i in range(len(q)):
            best = min(best, _seg_dist(p, q[i], q[(i + 1) % len(q)]).min())
    return float(best)


def _hand_shapes(point, angle):
    """The open hand's parts at `point` / `angle` as (rectangle corners, z range) in world."""
    u = np.array([np.cos(angle), np.sin(angle)])
    v = np.array([-u[1], u[0]])
    out = []
    for lo, hi in _FINGERS + _HAND:
        rect = np.array([point[:2] + u * a + v * b for a, b in
                         ((lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1]))])
        out.append((rect, (point[2] + lo[2], point[2] + hi[2])))
    return out


def hand_clearance(obstacles, point, angle, own=(), palm_drop=0.0):
    """Smallest horizontal gap between the open hand at `point` / `angle` and the obstacles
    ((rectangle, z range) pairs, see `Scene.rects`); 0 means a collision. `own`: the grasped
    object's parts, which only the palm must clear; `palm_drop`: how far a tilted hand's palm
    end dips below its untilted height."""
    best = np.inf
    shapes = _hand_shapes(point, angle)
    for k, (rect, (zlo, zhi)) in enumerate(shapes):
        palm = k == len(shapes) - 1
        if palm:
            zlo -= palm_drop
        centre = rect.mean(axis=0)
        for orect, (olo, ohi) in list(obstacles) + (list(own) if palm else []):
            if ohi <= zlo or zhi <= olo:
                continue
            # Cheap reject: bounding circles further apart than what already counts.
            rad = np.linalg.norm(rect - centre, axis=1).max()
            ocentre = orect.mean(axis=0)
            orad = np.linalg.norm(orect - ocentre, axis=1).max()
            if np.linalg.norm(centre - ocentre) - rad - orad > min(best, 0.05):
                continue
            best = min(best, polygon_gap(rect, orect))
    return best


WRIST = 0.30        # grip site to the wrist, along the hand
COMFORT_REACH = 0.72  # shoulder to wrist: the elbow is straight (joint 4 at its limit) ~0.77


def _radial(point, robot_base):
    d = np.asarray(point[:2], float) - robot_base[:2]
    return float(np.arctan2(d[1], d[0]))


def reach(point, robot_base, pitch=0.0):
    """Distance from the Panda's shoulder (0.333 m above its base) to its wrist when the grip
    site is at `point` and the hand points down, tilted by `pitch` away from the robot. At
    ~0.77 m the elbow is straight: the hand stops tracking sideways and loses its
    orientation."""
    az = _radial(point, robot_base)
    back = np.array([-np.cos(az) * np.sin(pitch), -np.sin(az) * np.sin(pitch), np.cos(pitch)])
    wrist = np.asarray(point, float) + WRIST * back
    return float(np.linalg.norm(wrist - (robot_base + np.array([0.0, 0.0, 0.333]))))


def pitch_for(point, robot_base, limit=np.radians(35.0)):
    """The least tilt (rad, 2.5 deg steps) that brings the wrist within COMFORT_REACH of the
    shoulder at `point`, and the direction it tilts along."""
    az = _radial(point, robot_base)
    for pitch in np.radians(np.arange(0.0, np.degrees(limit) + 0.1, 2.5)):
        if reach(point, robot_base, pitch) <= COMFORT_REACH:
            return float(pitch), az
    return float(limit), az


def plan_grasp(scene, name, obstacles, wrist_angle, robot_base, exclude=(), place=None):
    """Grasps of object `name`, best first: pinch across its narrowest direction if the
    fingers span it, else on the rim (a bowl) on the side with the most room. Ranked by the
    hand's clearance (capped: beyond 4 cm more room is not worth a longer reach or wrist turn),
    then by the reach at the pick and at `place` (x, y, z of the hand there), then the wrist
    turn. `obstacles`: (rectangle, z range) pairs of everything but the object
    (`obstacle_rects`); `exclude`: grasps already tried."""
    fp = scene.footprint(name)
    angles = np.linspace(0.0, np.pi, 36, endpoint=False)
    widths = np.array([fp.width_along(a)[0] for a in angles])
    candidates = []
    if widths.min() <= MAX_PINCH:
        for a, w in zip(angles, widths):
            if w > MAX_PINCH:
                continue
            a = wrap_half_turn(a, wrist_angle)
            centre = fp.centre_xy(a)
            across = np.array([-np.sin(a), np.cos(a)])
            length, _ = fp.width_along(a + np.pi / 2)
            # The pads' upper part, the palm clear of the top; never the fingertips on the
            # support.
            z = max(fp.bottom + FINGER_BELOW + 0.002, fp.top - PINCH_DEPTH)
            # Off-centre along a long object moves the palm off a neighbour.
            for shift in (0.0, 0.012, -0.012, 0.024, -0.024):
                if abs(shift) > length / 2 - 0.014:
                    continue
                xy = centre + shift * across
                # Narrower spans and central grasps hold better: count them as clearance.
                cost = 0.5 * (w - widths.min()) + 0.3 * abs(shift)
                candidates.append((np.array([xy[0], xy[1], z]), a, "pinch", cost))
    else:
        centre = (fp.lo[:2] + fp.hi[:2]) / 2.0
        radius = widths.max() / 2.0
        for a in np.linspace(-np.pi, np.pi, 48, endpoint=False):
            u = np.array([np.cos(a), np.sin(a)])
            # A deeper inset pulls the outer finger off a wall close by (a bowl in a drawer).
            for inset, cost in ((RIM_INSET, 0.0), (RIM_INSET + 0.006, 0.004)):
                xy = centre + (radius - inset) * u
                point = np.array([xy[0], xy[1], fp.top - RIM_DEPTH])
                candidates.append((point, wrap_half_turn(a, wrist_angle), "rim", cost))
    own = scene.rects(name)
    ranked = []
    for point, a, kind, penalty in candidates:
        pitch, az = pitch_for(point, robot_base)
        along = abs(np.cos(a - az))  # the hand's length along the tilt direction
        clear = hand_clearance(obstacles, point, a, own, 0.105 * along * np.sin(pitch) + 0.003)
        far = reach(point, robot_base)
        if place is not None:
            offset = point[:2] - fp.centre_xy(0.0)
            far = max(far, reach([place[0] + offset[0], place[1] + offset[1], place[2]],
                                 robot_base))
        turn = abs(a - wrist_angle)
        score = min(clear, 0.04) - penalty - 1.0 * max(0.0, far - COMFORT_REACH) - 0.01 * turn
        if clear < 0.003:
            score -= 1.0  # touching something: only if nothing else is free
        ranked.append((score, Grasp(point, a, kind, clear)))
    ranked.sort(key=lambda x: -x[0])
    grasps = [g for _, g in ranked]
    fresh = [g for g in grasps
             if not any(np.allclose(g.point, e.point, atol=0.01) for e in exclude)]
    return fresh or grasps


def _near(box, xy, radius):
    lo, hi = box
    return np.hypot(max(0.0, lo[0] - xy[0], xy[0] - hi[0]),
                    max(0.0, lo[1] - xy[1], xy[1] - hi[1])) < radius


def slide_out(obstacles, footprint, margin=0.01, longest=0.08):
    """A horizontal move that takes a grasped object out from under whatever hangs over it (a
    bowl in an open drawer, partly under the cabinet's top): lifted straight up, its far rim
    would catch and tip it out of the fingers. Zero when nothing is overhead."""
    c = (footprint.lo[:2] + footprint.hi[:2]) / 2.0
    r = (footprint.hi[:2] - footprint.lo[:2]) / 2.0

    def square(centre):
        return np.array([centre + [-r[0], -r[1]], centre + [r[0], -r[1]],
                         centre + [r[0], r[1]], centre + [-r[0], r[1]]])

    over = [rect for rect, (zlo, _) in obstacles
            if zlo > footprint.top - 0.01 and polygon_gap(square(c), rect) == 0.0]
    if not over:
        return np.zeros(2)
    away = c - np.mean([rect.mean(axis=0) for rect in over], axis=0)
    away /= max(np.linalg.norm(away), 1e-9)
    for dist in np.arange(0.005, longest + 1e-9, 0.005):
        moved = square(c + dist * away)
        if all(polygon_gap(moved, rect) > margin for rect in over):
            return dist * away
    return longest * away


class CarryProfile:
    """The height the held object's bottom must keep along the straight path from `start_xy`
    to `end_xy`: at each point, the highest obstacle box within `radius` + 2 cm of the rest of
    the path. It falls as tall things are left behind, so a bowl lifted off a cabinet comes
    down on the way (a high carry at the far side of the table straightens the arm)."""

    def __init__(self, obstacles, start_xy, end_xy, radius, margin=0.035, samples=26):
        self.start, self.end = np.asarray(start_xy, float), np.asarray(end_xy, float)
        reach_ = radius + 0.02
        ts = np.linspace(0.0, 1.0, samples)
        local = np.full(samples, -np.inf)
        for k, t in enumerate(ts):
            p = self.start + t * (self.end - self.start)
            for box in obstacles:
                if _near(box, p, reach_):
                    local[k] = max(local[k], box[1][2])
        # The maximum over what is still ahead.
        self.ts = ts
        self.ahead = np.maximum.accumulate(local[::-1])[::-1] + margin

    def progress(self, xy):
        seg = self.end - self.start
        n = seg @ seg
        return 0.0 if n < 1e-9 else float(np.clip((np.asarray(xy) - self.start) @ seg / n, 0, 1))

    def bottom_at(self, xy):
        k = int(np.searchsorted(self.ts, self.progress(xy) - 0.04))
        return float(self.ahead[min(k, len(self.ts) - 1)])

    @property
    def highest(self):
        return float(self.ahead[0])


def support_top(obstacles, xy, radius):
    """Top of whatever lies under a disc of `radius` at `xy` (where a placed object rests)."""
    return max((box[1][2] for box in obstacles if _near(box, xy, radius)), default=-np.inf)
