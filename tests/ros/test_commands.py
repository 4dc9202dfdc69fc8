"""The commands a controller takes (TwistStamped, PoseStamped, Float64, GripperCommand goals)
and the interlocks in front of them (enable_output, action_scale, step limits, the workspace
box, the watchdog), with real rclpy: a MoveIt-Servo-like twist subscriber, a Cartesian
controller's pose subscriber and a control_msgs/GripperCommand action server."""

import time

import numpy as np
from rclpy.action import ActionServer, GoalResponse
from rclpy.duration import Duration

from conftest import RELIABLE, INBOX, Harness, demo_frames
from control_msgs.action import GripperCommand
from geometry_msgs.msg import PoseStamped, TwistStamped
from std_msgs.msg import Float64

PERIOD_NS = 200_000_000  # the frames' stamps, 0.2 s apart: the measured control period
RELIABLE_IMAGES = ("-p", "image_qos_reliability:=reliable")
# Frames stamped ahead of the wall clock (to set the period) are not stale.
NO_STALENESS = ("-p", "stale_image_timeout:=0.0")


class Controller:
    """What a robot's stack would run beside the node: the end-effector pose publisher, the
    command subscribers and a gripper action server."""

    def __init__(self, h):
        self.h = h
        self.twists, self.poses, self.grippers, self.goals = [], [], [], []
        node = h.node
        node.create_subscription(TwistStamped, "/vla/twist_cmd", h._on(self.twists), INBOX)
        node.create_subscription(PoseStamped, "/vla/pose_cmd", h._on(self.poses), INBOX)
        node.create_subscription(Float64, "/vla/gripper_cmd", h._on(self.grippers), INBOX)
        self.ee_pub = node.create_publisher(PoseStamped, "/vla/ee_pose", RELIABLE)
        self.server = ActionServer(
            node, GripperCommand, "/gripper_controller/gripper_cmd",
            execute_callback=self._execute, goal_callback=lambda _: GoalResponse.ACCEPT,
        )

    def _execute(self, goal_handle):
        self.goals.append(goal_handle.request.command)
        goal_handle.succeed()
        result = GripperCommand.Result()
        result.position = goal_handle.request.command.position
        result.reached_goal = True
        return result

    def publish_ee(self, xyz):
        msg = PoseStamped()
        msg.header.frame_id = "base_link"
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = xyz
        msg.pose.orientation.w = 1.0
        # Reliable, but a loaded machine may take a while to acknowledge: send again.
        for _ in range(3):
            self.ee_pub.publish(msg)
            if self.ee_pub.wait_for_all_acked(Duration(seconds=5)):
                break
        else:
            raise AssertionError("the end-effector pose was never acknowledged")
        self.h.spin_until(lambda: False, 0.05)


def run_frames(h, frames, t0):
    """Each frame stamped PERIOD_NS after the one before, sent once its Action is back."""
    actions = []
    for i, rgb in enumerate(frames):
        msg = Harness.image(rgb, t0 + i * PERIOD_NS)
        h.image_pub.publish(msg)
        got = h.wait_for(h.actions, Harness.stamp_of(msg), 20)
        assert got is not None, f"no action for frame {i}"
        actions.append(got[1])
    return actions


def setup(start_node, harness, *params):
    node = start_node(*RELIABLE_IMAGES, *NO_STALENESS, *params)
    h = harness(image_qos=RELIABLE)
    c = Controller(h)
    h.wait_matched()
    return node, h, c


def test_twist_pose_and_gripper_follow_each_action(start_node, harness):
    node, h, c = setup(
        start_node, harness,
        "-p", "twist_output:=true", "-p", "pose_output:=true", "-p", "gripper_output:=true",
        "-p", "linear_scale:=[1.0, 2.0, 1.0]", "-p", "angular_scale:=[0.5, 1.0, 1.0]",
        "-p", "twist_frame_id:=panda_link0", "-p", "watchdog_timeout:=0.0",
    )
    assert h.spin_until(lambda: h.node.count_publishers("/vla/twist_cmd") > 0
                        and h.node.count_publishers("/vla/pose_cmd") > 0
                        and c.ee_pub.get_subscription_count() > 0)
    ee = (0.4, -0.1, 0.3)
    c.publish_ee(ee)
    h.instruct()
    frames = demo_frames()
    actions = run_frames(h, frames, time.time_ns())
    n = len(frames)
    assert h.spin_until(lambda: len(c.twists) == n - 1 and len(c.poses) == n and len(c.grippers) == n)
    h.spin_until(lambda: False, 0.3)
    # The first frame has no measured period: no twist for it; then one per action.
    assert len(c.twists) == n - 1
    scale = np.array([1.0, 2.0, 1.0, 0.5, 1.0, 1.0])
    for (_, twist), action in zip(c.twists, actions[1:]):
        t = twist.twist
        got = np.array([t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z])
        want = np.array(action.action[:6]) / (PERIOD_NS * 1e-9) * scale
        assert np.allclose(got, want, rtol=0, atol=1e-6), (got, want)
        assert twist.header.frame_id == "panda_link0"
    for (_, pose), action in zip(c.poses, actions):
        p = pose.pose.position
        assert np.allclose([p.x, p.y, p.z], np.add(ee, action.action[:3]), atol=1e-9)
        q = pose.pose.orientation
        assert abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1.0) < 1e-9
    assert [g.data for _, g in c.grippers] == [a.action[6] for a in actions]
    assert node.alive()


def hysteresis(values, threshold=0.5, band=0.1):
    """The states a gripper with hysteresis takes (open_high): a change only past the band."""
    state, states = None, []
    for v in values:
        new = "open" if v > threshold + band else "closed" if v < threshold - band else state
        new = new or ("open" if v >= threshold else "closed")
        if new != state:
            states.append(new)
        state = new
    return states


def test_gripper_goals_are_sent_on_state_changes_only(start_node, harness):
    node, h, c = setup(
        start_node, harness,
        "-p", "gripper_action:=true",
        "-p", "gripper_open_position:=0.085", "-p", "gripper_closed_position:=0.002",
        "-p", "gripper_max_effort:=35.0",
    )
    h.instruct()
    actions = run_frames(h, demo_frames(), time.time_ns())
    values = [a.action[6] for a in actions]
    states = hysteresis(values)
    bare = [v >= 0.5 for v in values]
    flips = 1 + sum(a != b for a, b in zip(bare, bare[1:]))
    # The fixture's frames hover at the threshold: a bare threshold would flip more often.
    assert len(states) < flips, (values, states)
    assert h.spin_until(lambda: len(c.goals) == len(states), 10), (c.goals, states)
    h.spin_until(lambda: False, 0.5)
    position = {"open": 0.085, "closed": 0.002}
    assert [g.position for g in c.goals] == [position[s] for s in states]
    assert all(g.max_effort == 35.0 for g in c.goals)
    kv = h.last_diagnostics(time.time_ns())
    assert kv["gripper_goals"] == str(len(states)), kv
    assert node.alive()


def test_nothing_is_commanded_while_output_is_disabled(start_node, harness):
    node, h, c = setup(start_node, harness, "-p", "enable_output:=false", "-p", "twist_output:=true")
    h.instruct()
    rgb = demo_frames()[0]
    stamp = time.time_ns()
    h.image_pub.publish(Harness.image(rgb, stamp))
    got = h.wait_for(h.cache, stamp, 20)
    assert got is not None, "diagnostics go out while output is disabled"
    assert not got[1].commands_enabled
    h.spin_until(lambda: False, 0.5)
    assert h.actions == [] and h.chunks == [] and c.twists == []
    (ok,) = h.set_params(enable_output=True)
    assert ok.successful, ok.reason
    h.spin_until(lambda: False, 0.2)
    _, action = h.send_and_wait(Harness.image(rgb, stamp + PERIOD_NS))
    _, diag = h.wait_for(h.cache, Harness.stamp_of(action))
    assert diag.commands_enabled
    assert h.spin_until(lambda: len(c.twists) == 1), "the first frame after enabling has a period"
    assert node.alive()


def test_scale_step_limits_and_workspace_clip_or_refuse_and_count(start_node, harness):
    node, h, c = setup(start_node, harness)
    h.instruct()
    rgb = demo_frames()[0]

    def act(**params):
        if params:
            assert all(r.successful for r in h.set_params(**params)), params
        assert h.reset().success
        return h.send_and_wait(Harness.image(rgb, time.time_ns()))[1]

    free = np.array(act().action)
    scaled = np.array(act(action_scale=0.5).action)
    assert np.allclose(scaled[:6], 0.5 * free[:6], atol=1e-12) and scaled[6] == free[6]

    # Step limits of 0.001 on the translations: clipped, counted on the step.
    limit = [0.001, 0.001, 0.001, 10.0, 10.0, 10.0, 10.0]
    clipped = act(action_scale=1.0, action_low=[-x for x in limit], action_high=limit)
    assert np.allclose(clipped.action[:3], np.clip(free[:3], -0.001, 0.001))
    _, limited = h.wait_for(h.cache, Harness.stamp_of(clipped))
    assert limited.limited_values == int(np.sum(np.abs(free[:3]) > 0.001)) > 0

    # Refused: no action, the reason in the step's diagnostics.
    assert all(r.successful for r in h.set_params(limit_violation="refuse"))
    assert h.reset().success
    stamp = time.time_ns()
    h.image_pub.publish(Harness.image(rgb, stamp))
    _, diag = h.wait_for(h.cache, stamp, 20)
    assert "step limit" in diag.last_error, diag.last_error
    assert h.wait_for(h.actions, stamp, timeout=0.5) is None

    # A workspace box needs the end-effector pose; with it, a box shrunk to the current
    # position holds the arm where it is.
    wide = [10.0] * 7
    results = h.set_params(limit_violation="clip", action_low=[-x for x in wide], action_high=wide,
                           workspace_min=[0.2, -0.2, 0.1], workspace_max=[0.2, -0.2, 0.1])
    assert all(r.successful for r in results), [r.reason for r in results]
    assert h.reset().success
    stamp = time.time_ns()
    h.image_pub.publish(Harness.image(rgb, stamp))
    _, diag = h.wait_for(h.cache, stamp, 20)
    assert "no end-effector pose" in diag.last_error, diag.last_error
    c.publish_ee((0.2, -0.2, 0.1))
    held = act()
    assert list(held.action[:3]) == [0.0, 0.0, 0.0] and np.allclose(held.action[3:], free[3:])
    kv = h.last_diagnostics(time.time_ns())
    assert kv["actions_refused"] == "2", kv
    assert kv["values_clipped"] == str(limited.limited_values + 3), kv
    bad = h.set_params(workspace_min=[0.3, 0.0, 0.0])
    assert not bad[0].successful and "workspace_min[0] 0.3 is above workspace_max[0] 0.2" in bad[0].reason
    assert node.alive()


def test_the_watchdog_sends_one_zero_twist_when_frames_stop(start_node, harness):
    node, h, c = setup(start_node, harness, "-p", "twist_output:=true", "-p", "watchdog_timeout:=0.6")
    h.instruct()
    run_frames(h, demo_frames()[:2], time.time_ns())
    assert h.spin_until(lambda: len(c.twists) == 2, 5), "a twist, then the watchdog's zero twist"
    h.spin_until(lambda: False, 1.0)
    assert len(c.twists) == 2, "once per outage"
    t = c.twists[1][1].twist
    assert [t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z] == [0.0] * 6
    kv = h.last_diagnostics(time.time_ns())
    assert kv["watchdog_stops"] == "1", kv
    assert "watchdog_timeout" in node.text()
    assert node.alive()


def transform(parent, child, xyz, yaw, stamp_ns):
    from geometry_msgs.msg import TransformStamped

    t = TransformStamped()
    t.header.frame_id, t.child_frame_id = parent, child
    t.header.stamp.sec, t.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = xyz
    t.transform.rotation.z, t.transform.rotation.w = np.sin(yaw / 2), np.cos(yaw / 2)
    return t


def test_the_end_effector_pose_comes_from_tf(start_node, harness):
    """MoveIt stacks publish TF, not a pose topic: with base_frame and ee_frame the node
    composes the chain between them from /tf_static and /tf (here world -> base static,
    base -> link1 dynamic and turned 90 degrees, link1 -> tool static), and a stale
    transform is no pose: the workspace box refuses, the pose target is not sent."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    node, h, c = setup(
        start_node, harness,
        "-p", "pose_output:=true", "-p", "watchdog_timeout:=0.0",
        "-p", "base_frame:=base", "-p", "ee_frame:=tool", "-p", "tf_timeout:=0.5",
    )
    static_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
    static_pub = h.node.create_publisher(TFMessage, "/tf_static", static_qos)
    tf_pub = h.node.create_publisher(TFMessage, "/tf", RELIABLE)
    assert h.spin_until(lambda: static_pub.get_subscription_count() > 0 and tf_pub.get_subscription_count() > 0
                        and h.node.count_publishers("/vla/pose_cmd") > 0)
    static_pub.publish(TFMessage(transforms=[
        transform("world", "base", (0.0, 0.0, 1.0), 0.0, 0),
        transform("link1", "tool", (0.5, 0.0, 0.0), 0.0, 0),
    ]))

    def fresh_link():
        tf_pub.publish(TFMessage(transforms=[transform("base", "link1", (0.2, 0.0, 0.0), np.pi / 2, time.time_ns())]))
        h.spin_until(lambda: False, 0.05)

    h.instruct()
    rgb = demo_frames()[0]
    fresh_link()
    stamp = time.time_ns()
    h.image_pub.publish(Harness.image(rgb, stamp))
    _, action = h.wait_for(h.actions, stamp, 20)
    assert h.spin_until(lambda: len(c.poses) == 1)
    p, q = c.poses[0][1].pose.position, c.poses[0][1].pose.orientation
    # The tool in base: link1 at (0.2, 0, 0) turned 90 degrees, the tool 0.5 m along its x.
    assert np.allclose([p.x, p.y, p.z], np.add((0.2, 0.5, 0.0), action.action[:3]), atol=1e-9), p
    assert abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1.0) < 1e-9

    # The dynamic link goes stale: no pose, so a workspace box refuses and says why.
    assert all(r.successful for r in h.set_params(workspace_min=[-5.0, -5.0, -5.0], workspace_max=[5.0, 5.0, 5.0]))
    h.spin_until(lambda: False, 0.8)
    assert h.reset().success
    stamp = time.time_ns()
    h.image_pub.publish(Harness.image(rgb, stamp))
    _, diag = h.wait_for(h.cache, stamp, 20)
    assert "no end-effector pose" in diag.last_error and "past tf_timeout" in diag.last_error, diag.last_error
    assert h.wait_for(h.actions, stamp, timeout=0.5) is None
    # Fresh again: acting resumes inside the box.
    fresh_link()
    stamp = time.time_ns()
    h.image_pub.publish(Harness.image(rgb, stamp))
    assert h.wait_for(h.actions, stamp, 20) is not None
    assert node.alive()
