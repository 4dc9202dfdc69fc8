"""What the scripted experts read from a LIBERO env: true body poses, the world footprint of an
object's collision geometry, the hand's pose and the gripper's opening.

Everything comes from MuJoCo's state (no camera), so the experts run without a renderer.
"""

import numpy as np

# MuJoCo geom types (mjtGeom).
_BOX, _MESH = 6, 7
_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


class Footprint:
    """An object's collision geometry in world coordinates, as points.

    Mesh geoms contribute their vertices, boxes their corners, other primitives a cube of their
    bounding radius: enough for heights, widths and clearances at the centimetre level.
    """

    def __init__(self, points):
        self.points = points

    @property
    def lo(self):
        return self.points.min(axis=0)

    @property
    def hi(self):
        return self.points.max(axis=0)

    @property
    def top(self):
        return float(self.points[:, 2].max())

    @property
    def bottom(self):
        return float(self.points[:, 2].min())

    def width_along(self, angle):
        """Extent of the footprint projected on the horizontal direction `angle` (rad), and the
        midpoint of that extent (the centre the fingers close on)."""
        d = np.array([np.cos(angle), np.sin(angle)])
        s = self.points[:, :2] @ d
        return float(s.max() - s.min()), float(s.max() + s.min()) / 2.0

    def centre_xy(self, angle):
        """Centre of the footprint's bounding rectangle aligned with `angle`."""
        _, along = self.width_along(angle)
        _, across = self.width_along(angle + np.pi / 2)
        d = np.array([np.cos(angle), np.sin(angle)])
        n = np.array([-d[1], d[0]])
        return along * d + across * n

class Scene:
    """Reads object and robot state from a LIBERO env (`OffScreenRenderEnv` or its `.env`)."""

    def __init__(self, env):
        self.env = getattr(env, "env", env)
        sim = self.env.sim
        self.model, self.data = sim.model, sim.data
        self.names = list(self.env.objects_dict) + list(self.env.fixtures_dict)
        self.body_id = dict(self.env.obj_body_id)
        self._geoms = {name: self._subtree_geoms(bid) for name, bid in self.body_id.items()}
        self.grip_site = self.model.site_name2id("gripper0_grip_site")
        robot = self.env.robots[0]
        self._finger_qpos = list(robot._ref_gripper_joint_pos_indexes)
        base = self.model.body_name2id(robot.robot_model.root_body)
        self.robot_base = np.array(self.data.body_xpos[base])

    def _subtree_geoms(self, root):
        m = self.model
        out = []
        for g in range(m.ngeom):
            if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
                continue  # visual only
            b = m.geom_bodyid[g]
            while b not in (0, root):
                b = m.body_parentid[b]
            if b == root:
                out.append(g)
        return out

    # --- objects -----------------------------------------------------------------------------

    def pos(self, name):
        """Body position (what LIBERO's predicates compare)."""
        return np.array(self.data.body_xpos[self.body_id[name]])

    def footprint(self, name):
        """All collision points of object `name` (widths, heights, grasp centres)."""
        parts = [self._geom_points(g) for g in self._geoms[name]]
        if not parts:  # no collision geometry: the body's origin
            parts.append(self.pos(name)[None, :])
        return Footprint(np.concatenate(parts))

    def boxes(self, name):
        """World axis-aligned boxes (lo, hi), one per collision geom of object `name`: the
        obstacles a hand or a carried object must clear (vertices alone miss large faces)."""
        return [(p.min(axis=0), p.max(axis=0)) for p in map(self._geom_points, self._geoms[name])]

    def rects(self, name):
        """Per collision geom of `name`: its footprint as an oriented rectangle (4 xy corners,
        counter-clockwise) and its height range. Rotated fixtures (a cabinet at 25 deg, its
        open drawer) need this: their axis-aligned boxes swallow the room beside them."""
        m, d = self.model, self.data
        out = []
        for g in self._geoms[name]:
            c, r = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
            if m.geom_type[g] == _MESH:
                mid = m.geom_dataid[g]
                start, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
                local = m.mesh_vert[start:start + n]
                lo, hi = local.min(axis=0), local.max(axis=0)
            elif m.geom_type[g] == _BOX:
                lo, hi = -m.geom_size[g], m.geom_size[g]
            else:
                lo, hi = -np.full(3, m.geom_rbound[g]), np.full(3, m.geom_rbound[g])
            corners = (lo + (hi - lo) * (_CORNERS + 1) / 2) @ r.T + c
            z = (corners[:, 2].min(), corners[:, 2].max())
            # A horizontal axis of the geom's frame (not its vertical one) orients the rectangle.
            axes = r[:2, :].T  # columns of r projected on xy, one row per axis
            k = int(np.argmax(np.linalg.norm(axes, axis=1) * (np.abs(r[2, :]) < 0.9)))
            a = axes[k] / (np.linalg.norm(axes[k]) or 1.0)
            b = np.array([-a[1], a[0]])
            pts = corners[:, :2]
            pa, pb = pts @ a, pts @ b
            rect = np.array([a * pa.min() + b * pb.min(), a * pa.max() + b * pb.min(),
                             a * pa.max() + b * pb.max(), a * pa.min() + b * pb.max()])
            out.append((rect, z))
        return out

    def _geom_points(self, g):
        m, d = self.model, self.data
        c, r = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
        if m.geom_type[g] == _MESH:
            mid = m.geom_dataid[g]
            start, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
            return m.mesh_vert[start:start + n] @ r.T + c
        if m.geom_type[g] == _BOX:
            return (_CORNERS * m.geom_size[g]) @ r.T + c
        return _CORNERS * m.geom_rbound[g] + c

    def site_pos(self, name):
        return np.array(self.data.site_xpos[self.model.site_name2id(name)])

    def in_contact(self, a, b):
        """Whether objects `a` and `b` touch (any of their collision geoms)."""
        ga, gb = set(self._geoms[a]), set(self._geoms[b])
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            if (c.geom1 in ga and c.geom2 in gb) or (c.geom1 in gb and c.geom2 in ga):
                return True
        return False

    # --- robot -------------------------------------------------------------------------------

    def hand_pos(self):
        """The grip site (between the finger pads): OSC_POSE's controlled point."""
        return np.array(self.data.site_xpos[self.grip_site])

    def hand_mat(self):
        return np.array(self.data.site_xmat[self.grip_site]).reshape(3, 3)

    def finger_opening(self):
        """Distance between the two finger joints' positions (0 closed, ~0.08 open)."""
        q = self.data.qpos[self._finger_qpos]
        return float(q[0] - q[1])
