"""The RunPolicy action with real rclpy: a goal runs its instruction until a true on
/vla/task_success, max_steps, a cancel (after which no command goes out) or a new goal."""

import time

from rclpy.action import ActionClient
from action_msgs.msg import GoalStatus
from std_msgs.msg import Bool

from conftest import RELIABLE, Harness, demo_frames
from gated_vla_msgs.action import RunPolicy

RESULT = RunPolicy.Result


class Runner:
    """An rclpy action client of ~/run_policy and a camera that keeps publishing."""

    def __init__(self, h):
        self.h = h
        self.client = ActionClient(h.node, RunPolicy, "/gated_vla_node/run_policy")
        self.success_pub = h.node.create_publisher(Bool, "/vla/task_success", RELIABLE)
        self.rgb = demo_frames()[0]
        self.last_frame = 0.0
        h.wait_matched()
        # No pause after readiness: the server waits for our reply readers itself.
        assert h.spin_until(self.client.server_is_ready, 10), "no RunPolicy server"
        assert h.spin_until(lambda: self.success_pub.get_subscription_count() > 0, 10)

    def pump(self, cond, timeout=20.0):
        """Spins until `cond`, publishing a freshly stamped frame every 0.1 s."""

        def step():
            if time.monotonic() - self.last_frame > 0.1:
                self.last_frame = time.monotonic()
                self.h.image_pub.publish(Harness.image(self.rgb, time.time_ns()))
            return cond()

        return self.h.spin_until(step, timeout)

    def send(self, instruction="pick up the red block", max_steps=0, max_duration=0.0):
        feedback = []
        goal = RunPolicy.Goal(instruction=instruction, max_steps=max_steps, max_duration=max_duration)
        handle = self.h.call(self.client.send_goal_async(goal, feedback_callback=lambda f: feedback.append(f.feedback)))
        assert handle.accepted
        return handle, handle.get_result_async(), feedback

    def result(self, future, timeout=20.0):
        assert self.pump(future.done, timeout), "no result"
        return future.result()


def actions_after(h, t0):
    return [m for t, m in h.actions if t > t0]


def test_a_goal_runs_until_the_success_topic_says_done(start_node, harness):
    node = start_node()
    h = harness()
    r = Runner(h)
    _, result, feedback = r.send()
    # A step counts once its diagnostics are out (they follow its action).
    assert r.pump(lambda: len(h.actions) >= 3 and len(h.cache) >= 3), "the goal's instruction acts on the frames"
    r.success_pub.publish(Bool(data=True))
    res = r.result(result)
    assert res.status == GoalStatus.STATUS_SUCCEEDED
    assert res.result.outcome == RESULT.SUCCEEDED and res.result.steps >= 3, res.result
    assert [f.step for f in feedback] == list(range(1, len(feedback) + 1))
    assert len(feedback) >= 3 and feedback[-1].cache_state != ""
    assert 0.0 <= feedback[-1].gate_rate <= 1.0
    sent = [tuple(m.action) for _, m in h.actions]
    assert all(tuple(f.last_action) in sent for f in feedback[1:]), "feedback carries the action sent"
    assert node.alive()


def test_a_goal_stops_at_max_steps_and_no_command_follows(start_node, harness):
    start_node()
    h = harness()
    r = Runner(h)
    r.pump(lambda: False, 0.5)
    assert h.actions == [], "no instruction yet: frames do not act"
    _, result, feedback = r.send(max_steps=3)
    res = r.result(result)
    assert res.status == GoalStatus.STATUS_ABORTED
    assert res.result.outcome == RESULT.MAX_STEPS and res.result.steps == 3, res.result
    ended = time.time_ns()
    r.pump(lambda: False, 1.0)
    assert len(h.actions) == 3 and len(feedback) == 3
    assert actions_after(h, ended + 200_000_000) == []


def test_cancel_stops_commands_at_once(start_node, harness):
    start_node()
    h = harness()
    r = Runner(h)
    handle, result, _ = r.send(max_duration=60.0)
    assert r.pump(lambda: len(h.actions) >= 2)
    cancel = h.call(handle.cancel_goal_async())
    canceled = time.time_ns()
    assert len(cancel.goals_canceling) == 1
    res = r.result(result)
    assert res.status == GoalStatus.STATUS_CANCELED and res.result.outcome == RESULT.CANCELED
    r.pump(lambda: False, 1.0)
    # No frame sent after the cancel was answered is acted on, and nothing arrives late.
    assert [m for _, m in h.actions if Harness.stamp_of(m) > canceled] == []
    assert actions_after(h, canceled + 300_000_000) == []


def test_a_new_goal_preempts_the_running_one(start_node, harness):
    start_node()
    h = harness()
    r = Runner(h)
    _, first, _ = r.send("pick up the red block")
    assert r.pump(lambda: len(h.actions) >= 2)
    _, second, feedback = r.send("put the bowl on the plate", max_steps=2)
    res = r.result(first)
    assert res.status == GoalStatus.STATUS_ABORTED and res.result.outcome == RESULT.PREEMPTED
    res = r.result(second)
    assert res.result.outcome == RESULT.MAX_STEPS and res.result.steps == 2
    assert [f.step for f in feedback] == [1, 2], "the new goal counts its own steps"
    episodes = {m.episode for _, m in h.actions}
    assert len(episodes) == 2, "each goal is an episode of its own"


def test_faults_in_a_row_end_the_goal_with_fault(start_node, harness):
    """Frames the node cannot use (here an encoding it refuses) five times in a row: the
    policy cannot make progress, and the goal ends with FAULT rather than run on forever."""
    start_node()
    h = harness()
    r = Runner(h)
    bad = Harness.image(r.rgb, time.time_ns())
    bad.encoding = "nv12"
    _, result, _ = r.send(max_duration=60.0)

    def refused_frames():
        if time.monotonic() - r.last_frame > 0.1:
            r.last_frame = time.monotonic()
            bad.header.stamp.sec, bad.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
            h.image_pub.publish(bad)
        return result.done()

    assert h.spin_until(refused_frames, 20), "no result"
    res = result.result()
    assert res.status == GoalStatus.STATUS_ABORTED and res.result.outcome == RESULT.FAULT, res.result
    assert "5 faults in a row" in res.result.message and "unsupported encoding" in res.result.message
    assert h.actions == []


def test_deactivate_ends_the_running_goal(start_node, harness):
    from test_lifecycle import Lifecycle
    from lifecycle_msgs.msg import Transition

    start_node()
    h = harness()
    r = Runner(h)
    lifecycle = Lifecycle(h)
    _, result, _ = r.send(max_duration=60.0)
    assert r.pump(lambda: len(h.actions) >= 2)
    assert lifecycle.set(Transition.TRANSITION_DEACTIVATE)
    deactivated = time.time_ns()
    res = r.result(result)
    assert res.status == GoalStatus.STATUS_ABORTED and res.result.outcome == RESULT.FAULT, res.result
    assert res.result.message == "the node was deactivated"
    r.pump(lambda: False, 1.0)
    assert actions_after(h, deactivated + 300_000_000) == []
