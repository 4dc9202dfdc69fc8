"""Scripted LIBERO experts on true body poses, acting through OSC_POSE deltas.

`Expert(env)` reads the task's BDDL goal and solves the pick-and-place goals of libero_spatial
(`On(bowl, plate)`), libero_object (`In(object, basket_contain_region)`) and the pick-and-place
tasks of libero_goal (`On(x, region or object)`) as one skill, `PickPlace`: approach above a
planned grasp, descend, close, lift to a height that clears everything on the way, steer the
held object (not the hand) over the target, lower it onto its support, open, retreat.
libero_goal's `Turnon(stove)` is `articulated.TurnKnob`. Goals it has no skill for (opening a
drawer, pushing a plate) raise `Unsupported`.

Actions come out in LIBERO's env convention (xyz / axis-angle deltas in [-1, 1], gripper -1
open, +1 close); `to_policy` converts one to OpenVLA's data convention (gripper 1 open, 0 close).
"""

import numpy as np

from articulated import TurnKnob
from control import PoseController, finger_angle_of, hand_pitched
from planning import (FINGER_BELOW, MAX_PINCH, CarryProfile, obstacle_rects, pitch_for, plan_grasp,
                      slide_out, support_top)
from scene import Scene

OPEN, CLOSE = -1.0, 1.0


def to_policy(action):
    """Env action -> OpenVLA's data convention: the same 6 deltas, gripper 1 = open,
    0 = close (the inverse of the eval's `invert(binarize(2g - 1))`)."""
    out = np.asarray(action, np.float32).copy()
    out[6] = 0.0 if action[6] > 0 else 1.0
    return out


def from_policy(action):
    """OpenVLA's convention -> env (what OpenVLA's LIBERO eval does to the model's output)."""
    out = np.asarray(action, np.float64).copy()
    g = 2.0 * out[6] - 1.0
    out[6] = -np.sign(g) if g != 0 else -1.0
    return out


class Unsupported(Exception):
    """The task's goal is not one the experts solve."""


def _goal(env):
    inner = getattr(env, "env", env)
    goal = inner.parsed_problem["goal_state"]
    if len(goal) != 1:
        raise Unsupported(f"goal {goal}: only single-predicate goals")
    pred = [p.lower() if i == 0 else p for i, p in enumerate(goal[0])]
    return pred


class PickPlace:
    """Pick object `held` and put it on / in `target` (an object or a region site).

    Phases: plan -> approach (above the grasp) -> descend -> close -> [slide (out from under
    an overhang)] -> lift (to the carry
    height) -> carry (the held object steered over the target, coming down as obstacles are
    left behind) -> lower (until it touches down or stalls) -> release -> retreat. A grasp
    that does not lift the object, or an object dropped on the way, goes back to plan with
    the next grasp candidate.
    """

    def __init__(self, scene, held, target, target_is_site, floor):
        self.s, self.held, self.target = scene, held, target
        self.target_is_site, self.floor = target_is_site, floor
        self.ctl = PoseController()
        self.phase, self.t = "plan", 0
        self.tried = []

    # --- geometry ----------------------------------------------------------------------------

    def _obstacles(self, skip):
        """Axis-aligned boxes of everything but `skip`, the table (or floor) included."""
        out = [(np.array([-10.0, -10.0, self.floor - 0.05]), np.array([10.0, 10.0, self.floor]))]
        for name in self.s.names:
            if name not in skip:
                out.extend(self.s.boxes(name))
        return out

    def _rects(self, skip):
        """Oriented footprints of everything but `skip` (for the hand's clearance)."""
        return obstacle_rects(self.s, skip, self.floor)

    def _target_xy(self):
        if self.target_is_site:
            return self.s.site_pos(self.target)[:2]
        return self.s.pos(self.target)[:2]

    def _target_parent(self):
        if not self.target_is_site:
            return self.target
        for name in self.s.names:
            if self.target.startswith(name + "_"):
                return name
        return None

    def _resting_on_target(self):
        """The held object touches its target (an object) or the region's owner."""
        parent = self._target_parent()
        return parent is not None and self.s.in_contact(self.held, parent)

    # --- the skill ---------------------------------------------------------------------------

    def _plan(self):
        s = self.s
        fp = s.footprint(self.held)
        self.radius = max(fp.width_along(a)[0] for a in np.linspace(0, np.pi, 8)) / 2.0
        obstacles = self._obstacles({self.held})
        txy = self._target_xy()
        # Where the hand roughly ends: a few centimetres above the support at the target.
        place = (txy[0], txy[1], support_top(obstacles, txy, 0.03) + 0.05)
        grasps = plan_grasp(s, self.held, self._rects({self.held}), finger_angle_of(s.hand_mat()),
                            s.robot_base, exclude=self.tried, place=place)
        self.grasp = grasps[0]
        self.tried.append(self.grasp)
        hand = s.hand_pos()
        # Approach just high enough: the fingertips over the object's top and over everything
        # under the way there (a high approach at the far side straightens the arm).
        way = CarryProfile(obstacles, hand[:2], self.grasp.point[:2], 0.06, margin=0.0)
        self.hover = max(self.grasp.point[2] + 0.04, fp.top + FINGER_BELOW + 0.015,
                         way.highest + FINGER_BELOW + 0.03)
        self.rising = hand[2] < self.hover - 0.02
        self.profile = CarryProfile(obstacles, fp.centre_xy(0.0), txy, self.radius)

    def _goto(self, pos, speed=1.0):
        # Tilt the hand where a straight-down one would straighten the arm.
        pitch, azimuth = pitch_for(pos, self.s.robot_base)
        rot = hand_pitched(self.grasp.angle, pitch, azimuth)
        return self.ctl(self.s.hand_pos(), self.s.hand_mat(), pos, rot, speed=speed)

    def _next(self, phase):
        self.phase, self.t = phase, 0
        self.ctl.reset()

    def _carry_z(self, hand_z, held_xy):
        """The hand height that puts the held object's lowest point (measured now: a bowl held
        by its rim tilts and hangs lower on the far side) where the carry profile wants it, and
        how far short of that it is."""
        want = max(self.profile.bottom_at(held_xy), self.lift_bottom)
        short = want - self.s.footprint(self.held).bottom
        return hand_z + short, short

    def step(self):
        """One control step: (6 arm deltas, gripper command)."""
        s = self.s
        self.t += 1
        hand = s.hand_pos()
        if self.phase == "plan":
            self._plan()
            self._next("approach")
        if self.phase == "approach":
            above = np.array([*self.grasp.point[:2], self.hover])
            goal = above
            # Below the hover height and not yet there: rise first, no sweeping low (once
            # risen, a dip while moving fast sideways does not count).
            if self.rising and hand[2] > self.hover - 0.01:
                self.rising = False
            if self.rising and np.linalg.norm(hand[:2] - goal[:2]) > 0.03:
                goal = np.array([hand[0], hand[1], self.hover])
            a, _ = self._goto(goal)
            if np.linalg.norm(hand - above) < 0.012:
                self._next("descend")
            return a, OPEN
        if self.phase == "descend":
            # Down fast while high, slowly over the last few centimetres.
            z_cap = float(np.clip(abs(hand[2] - self.grasp.point[2]) * 10.0, 0.25, 1.0))
            a, err = self._goto(self.grasp.point, speed=(0.6, z_cap))
            if err < 0.006 or (self.t > 25 and err < 0.02) or self.t > 40:
                self._next("close")
            return a, OPEN
        if self.phase == "close":
            a, _ = self._goto(self.grasp.point, speed=0.3)
            if self.t >= 10:  # the gripper is rate-limited: ~8 steps to close
                fp = s.footprint(self.held)
                self.slide = slide_out(self._rects({self.held}), fp)
                self.slide_from = hand.copy()
                # At least 3 cm off the support before moving sideways.
                self.lift_bottom = fp.bottom + 0.03
                self._next("slide" if np.any(self.slide) else "lift")
                self.lift_from, self.held_from = hand.copy(), s.pos(self.held)
            return a, CLOSE
        if self.phase == "slide":
            # Out from under an overhang first, a few millimetres up.
            goal = self.slide_from + np.array([*self.slide, 0.004])
            a, err = self._goto(goal, speed=0.4)
            if err < 0.008 or self.t > 30:
                self.lift_from, self.held_from = hand.copy(), s.pos(self.held)
                self._next("lift")
            return a, CLOSE
        if self.phase == "lift":
            held = s.pos(self.held)
            goal_z, short = self._carry_z(hand[2], held[:2])
            a, err = self._goto(np.array([*self.lift_from[:2], goal_z]), speed=0.7)
            rose = hand[2] - self.lift_from[2]
            if rose > 0.03 and held[2] - self.held_from[2] < 0.5 * rose:
                self._next("regrasp")  # the object stayed behind
                return a, OPEN
            if short < 0.005:
                self.grip_offset = held - hand
                self._next("carry")
            return a, CLOSE
        if self.phase in ("carry", "lower"):
            held = s.pos(self.held)
            # Dropped (or knocked out of the fingers): it moved 4 cm relative to the hand.
            if np.linalg.norm(held - hand - self.grip_offset) > 0.04:
                self._next("regrasp")
                return np.zeros(6), OPEN
            off = self._target_xy() - held[:2]
            xy = hand[:2] + off  # steer the object, not the hand
            if self.phase == "carry":
                goal_z, short = self._carry_z(hand[2], held[:2])
                # Sideways at speed only once high enough: the profile assumes it.
                a, _ = self._goto(np.array([*xy, goal_z]), speed=(0.8 if short < 0.01 else 0.25, 0.8))
                if np.linalg.norm(off) < 0.012:
                    fp = s.footprint(self.held)
                    under = support_top(self._obstacles({self.held}), self._target_xy(),
                                        self.radius * 0.6)
                    # Aim a little below the support: contact (or a stall) ends the descent.
                    self.lower_z = hand[2] - (fp.bottom - under) - 0.01
                    self.lowest, self.low_t = np.inf, 0
                    self._next("lower")
                return a, CLOSE
            # Down fast while high, slowly over the last few centimetres.
            z_cap = float(np.clip(abs(hand[2] - self.lower_z) * 12.0, 0.15, 0.8))
            a, _ = self._goto(np.array([*xy, self.lower_z]), speed=(0.8, z_cap))
            if held[2] < self.lowest - 0.001:
                self.lowest, self.low_t = held[2], self.t
            stalled = self.t - self.low_t >= 4  # not 1 mm lower in 4 steps
            if self._resting_on_target() or stalled or self.t > 60:
                self.release_from = hand.copy()
                self._next("release")
            return a, CLOSE
        if self.phase == "release":
            # Hold still while the fingers open.
            a, _ = self._goto(self.release_from, speed=0.3)
            if s.finger_opening() > 0.07 or self.t >= 12:
                up = hand.copy()
                if self.grasp.kind == "rim":
                    # Centre the open fingers on the wall they held before going up, so
                    # that neither drags the object along.
                    u = np.array([np.cos(self.grasp.angle), np.sin(self.grasp.angle)])
                    if (hand[:2] - s.pos(self.held)[:2]) @ u < 0:
                        u = -u
                    up[:2] += 0.012 * u
                self.retreat_to = up
                self._next("retreat")
            return a * np.array([1, 1, 1, 0, 0, 0]), OPEN
        if self.phase == "retreat":
            goal = self.retreat_to.copy()
            if np.linalg.norm(hand[:2] - goal[:2]) < 0.004 or self.t > 6:
                goal[2] += 0.10
            a, _ = self._goto(goal, speed=0.5)
            return a, OPEN
        if self.phase == "regrasp":
            # Open, back up, then the next grasp candidate.
            a, _ = self._goto(np.array([hand[0], hand[1], hand[2] + 0.05]), speed=0.5)
            if self.t >= 8:
                self._next("plan")
            return a, OPEN
        raise AssertionError(self.phase)


class Expert:
    """The scripted expert for the task of `env` (an `OffScreenRenderEnv`). Call `act()` once a
    step after the wait steps; it returns the 7-D env action."""

    def __init__(self, env):
        self.env = env
        pred = _goal(env)
        self.scene = Scene(env)
        inner = getattr(env, "env", env)
        names = set(self.scene.names)
        floor = self._floor()
        if pred[0] in ("on", "in") and pred[1] in names:
            held, target = pred[1], pred[2]
            site = target not in names
            if site and target not in inner.object_sites_dict:
                raise Unsupported(f"goal {pred}: unknown target")
            if site and getattr(inner.object_sites_dict[target], "joints", None) \
                    and not inner.object_states_dict[target].is_open():
                raise Unsupported(f"goal {pred}: {target} is in a closed drawer (opening "
                                  "drawers is not done)")
            fp = self.scene.footprint(held)
            wide = min(fp.width_along(a)[0] for a in np.linspace(0, np.pi, 18)) > MAX_PINCH
            if wide and fp.top - fp.bottom < 0.03:
                raise Unsupported(f"goal {pred}: {held} is too wide to pinch and too flat "
                                  "for a rim grasp (it would have to be pushed)")
            self.skill = PickPlace(self.scene, held, target, site, floor)
        elif pred[0] == "turnon" and pred[1] in names:
            joints = inner.get_object(pred[1]).joints
            if len(joints) != 1:
                raise Unsupported(f"goal {pred}: a knob with {len(joints)} joints")
            self.skill = TurnKnob(self.scene, joints[0])
        else:
            raise Unsupported(f"goal {pred}: no expert for it yet")
        self.goal = pred
        self.phase_steps = {}  # steps spent per phase, for the results

    def _floor(self):
        try:
            return float(self.scene.site_pos("table_top")[2])
        except Exception:
            return 0.0

    @property
    def phase(self):
        return self.skill.phase

    def describe(self):
        """One line of state for traces."""
        sk, sc = self.skill, self.scene
        line = f"hand {sc.hand_pos().round(3)} open {sc.finger_opening():.3f}"
        if isinstance(sk, PickPlace):
            held = sc.pos(sk.held)
            line += f" held {held.round(3)} to target {(sk._target_xy() - held[:2]).round(3)}"
        elif isinstance(sk, TurnKnob):
            line += f" knob {sk._qpos():.3f}" if sk.phase != "plan" else ""
        return line

    def act(self):
        delta, grip = self.skill.step()
        self.phase_steps[self.phase] = self.phase_steps.get(self.phase, 0) + 1
        return np.concatenate([np.clip(delta, -1.0, 1.0), [grip]])
