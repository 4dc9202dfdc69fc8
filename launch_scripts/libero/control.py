"""Pose control through OSC_POSE deltas.

LIBERO's OSC_POSE controller takes a delta in [-1, 1] per axis, scaled to +-0.05 m and
+-0.5 rad (axis-angle, world frame) and applied to the *current* pose each step. Its
impedance (kp 150) leaves the hand ~1 cm short of a goal under gravity and contact, so a pure
proportional law stalls; an integral term on the position error closes that gap.
"""

import numpy as np

POS_SCALE = 0.05  # metres per unit of action
ROT_SCALE = 0.5   # radians per unit of action

# The grip site's frame (what OSC_POSE controls) with the hand pointing down and the fingers
# closing along world y, how LIBERO's Panda starts: the site's x axis is the finger axis.
HAND_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def hand_down(finger_angle):
    """Orientation of a downward hand whose fingers close along the horizontal direction
    `finger_angle` (rad from world x). Fingers are symmetric, so angle and angle + pi are the
    same grasp: the caller picks the one nearer the wrist's current turn."""
    return rot_z(finger_angle - np.pi / 2) @ HAND_DOWN


def rot_axis(axis, angle):
    """Rotation by `angle` about unit `axis` (Rodrigues)."""
    axis = np.asarray(axis, float)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def hand_pitched(finger_angle, pitch, azimuth):
    """`hand_down(finger_angle)` with the fingertips tilted by `pitch` (rad) away from the
    robot along the horizontal direction `azimuth`: the wrist then sits back and lower, which
    is what lets a straightened arm reach the far side of the table."""
    r = hand_down(finger_angle)
    if pitch == 0.0:
        return r
    across = np.array([-np.sin(azimuth), np.cos(azimuth), 0.0])  # z x radial
    return rot_axis(across, -pitch) @ r


def finger_angle_of(mat):
    """The horizontal direction the fingers close along (the grip site's x axis)."""
    x = mat[:, 0]
    return float(np.arctan2(x[1], x[0]))


def wrap_half_turn(angle, near):
    """`angle` or `angle + pi`, whichever is within pi/2 of `near`."""
    d = (angle - near + np.pi / 2) % np.pi - np.pi / 2
    return near + d


def axis_angle(r):
    """Axis-angle vector of rotation matrix `r` (robust near 0 and pi)."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    if angle > np.pi - 1e-4:
        # Near a half turn: axis from the diagonal.
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        axis[(i + 1) % 3] *= np.sign(r[i, (i + 1) % 3] + r[(i + 1) % 3, i]) or 1.0
        axis[(i + 2) % 3] *= np.sign(r[i, (i + 2) % 3] + r[(i + 2) % 3, i]) or 1.0
        return axis / np.linalg.norm(axis) * angle
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w / (2.0 * np.sin(angle)) * angle


class PoseController:
    """Proportional-integral law from (target position, target orientation) to the 6 OSC_POSE
    inputs. `reset()` at each new target so that the integral of the last one does not carry.

    kp is in action units per metre: 20 asks for the whole error as this step's delta (the arm
    lags behind its goal, so that converges without overshoot). The integral (metre-steps,
    clipped) adds up to ki * i_limit action units to push through the impedance's offset.
    """

    def __init__(self, kp=20.0, ki=2.0, i_limit=0.2, kr=1.0, speed=1.0):
        self.kp, self.ki, self.i_limit, self.kr = kp, ki, i_limit, kr
        self.speed = speed
        self.integral = np.zeros(3)

    def reset(self):
        self.integral[:] = 0.0

    def __call__(self, pos, mat, target_pos, target_mat, speed=None):
        err = np.asarray(target_pos) - pos
        # Integrate only near the goal: far away the proportional term saturates anyway and
        # the integral would only wind up and overshoot.
        if np.linalg.norm(err) < 0.03:
            self.integral = np.clip(self.integral + err, -self.i_limit, self.i_limit)
        else:
            self.integral *= 0.5
        move = np.clip(self.kp * err + self.ki * self.integral, -1.0, 1.0)
        limit = self.speed if speed is None else speed
        if isinstance(limit, tuple):
            # Separate caps: steer sideways at full gain while going down slowly.
            xy_cap, z_cap = limit
            peak = np.abs(move[:2]).max()
            if peak > xy_cap:
                move[:2] *= xy_cap / peak
            move[2] = np.clip(move[2], -z_cap, z_cap)
        else:
            peak = np.abs(move).max()
            if peak > limit:
                move *= limit / peak  # keep the direction, cap the speed
        rot = np.clip(axis_angle(np.asarray(target_mat) @ mat.T) * self.kr / ROT_SCALE, -1.0, 1.0)
        return np.concatenate([move, rot]), float(np.linalg.norm(err))
