"""Skills beyond pick-and-place, for libero_goal: turning the stove's knob. Same conventions
as `expert.PickPlace`: `step()` returns (6 arm deltas, gripper command) and `phase` names what
it is doing.

Not solved (libero_goal tasks 0, 3, 5): the cabinet's drawers leave 1.6 cm between a handle
bar and the drawer front, where a Panda finger is 1.8 cm across, and a grasp of the bar from
above puts the palm (+-0.105 m along the fingers' axis) into the cabinet face; pushing the
plate to the stove's front starts 3 cm from those handles, which the descending hand hits.
"""

import numpy as np

from control import PoseController, finger_angle_of, hand_pitched, wrap_half_turn
from planning import pitch_for

OPEN, CLOSE = -1.0, 1.0


class _Skill:
    def __init__(self, scene):
        self.s = scene
        self.ctl = PoseController()
        self.phase, self.t = "plan", 0
        self.angle = finger_angle_of(scene.hand_mat())

    def _next(self, phase):
        self.phase, self.t = phase, 0
        self.ctl.reset()

    def _goto(self, pos, speed=1.0, angle=None):
        pitch, azimuth = pitch_for(pos, self.s.robot_base)
        rot = hand_pitched(self.angle if angle is None else angle, pitch, azimuth)
        return self.ctl(self.s.hand_pos(), self.s.hand_mat(), pos, rot, speed=speed)


class TurnKnob(_Skill):
    """Turn a knob (a hinge about z, e.g. the flat stove's `button`) by `turn` rad: pinch its
    fin across its thin side, then swing the hand about the hinge."""

    def __init__(self, scene, joint, turn=0.8):
        super().__init__(scene)
        m = scene.model
        self.jid = m.joint_name2id(joint)
        self.body = m.jnt_bodyid[self.jid]
        self.turn = turn

    def _qpos(self):
        return float(self.s.data.qpos[self.s.model.jnt_qposadr[self.jid]])

    def _plan(self):
        s, m, d = self.s, self.s.model, self.s.data
        # The fin: the knob's tallest collision box.
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == self.body
                 and (m.geom_contype[g] or m.geom_conaffinity[g])]
        fin = max(geoms, key=lambda g: s._geom_points(g)[:, 2].max())
        pts = s._geom_points(fin)
        r = d.geom_xmat[fin].reshape(3, 3)
        size = m.geom_size[fin]
        # The fingers close across the fin's thinnest horizontal axis.
        axes = [k for k in range(3) if abs(r[2, k]) < 0.5]
        thin = min(axes, key=lambda k: size[k])
        a = float(np.arctan2(r[1, thin], r[0, thin]))
        self.angle = wrap_half_turn(a, finger_angle_of(s.hand_mat()))
        top = pts[:, 2].max()
        self.grip = np.array([*d.geom_xpos[fin][:2], top - 0.018])
        self.hinge = np.array(d.xpos[self.body])
        self.start_q = self._qpos()

    def step(self):
        s = self.s
        self.t += 1
        hand = s.hand_pos()
        if self.phase == "plan":
            self._plan()
            self._next("approach")
        if self.phase == "approach":
            above = self.grip + np.array([0.0, 0.0, 0.06])
            a, err = self._goto(above)
            if err < 0.012:
                self._next("descend")
            return a, OPEN
        if self.phase == "descend":
            z_cap = float(np.clip(abs(hand[2] - self.grip[2]) * 10.0, 0.25, 1.0))
            a, err = self._goto(self.grip, speed=(0.6, z_cap))
            if err < 0.006 or self.t > 30:
                self._next("close")
            return a, OPEN
        if self.phase == "close":
            a, _ = self._goto(self.grip, speed=0.3)
            if self.t >= 10:
                self._next("turn")
            return a, CLOSE
        if self.phase == "turn":
            # Lead the knob by 0.25 rad: the hand swings about the hinge, the wrist turns with it.
            done = self._qpos() - self.start_q
            goal = min(done + 0.25, self.turn)
            c, s_ = np.cos(goal), np.sin(goal)
            rz = np.array([[c, -s_], [s_, c]])
            pos = self.grip.copy()
            pos[:2] = self.hinge[:2] + rz @ (self.grip[:2] - self.hinge[:2])
            a, _ = self._goto(pos, speed=0.5, angle=self.angle + goal)
            if done >= self.turn - 0.05 or self.t > 60:
                self.release_at = hand.copy()
                self._next("release")
            return a, CLOSE
        if self.phase == "release":
            a, _ = self._goto(self.release_at, speed=0.3, angle=self.angle + self.turn)
            if self.t >= 8:
                self._next("retreat")
            return a * np.array([1, 1, 1, 0, 0, 0]), OPEN
        if self.phase == "retreat":
            a, _ = self._goto(self.release_at + np.array([0, 0, 0.08]), speed=0.5,
                              angle=self.angle + self.turn)
            return a, OPEN
        raise AssertionError(self.phase)
