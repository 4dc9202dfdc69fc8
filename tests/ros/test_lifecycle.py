"""gated_vla_node as a managed node, driven with real rclpy through lifecycle_msgs:
configure loads the checkpoint (and makes again the subscriptions and command outputs whose
parameters changed), activate starts the worker, deactivate stops commands and drops the
cache, cleanup frees the model, shutdown finalizes; a checkpoint that does not load fails
configure cleanly and the node stays up."""

import time

from lifecycle_msgs.msg import State, Transition, TransitionEvent
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.qos import ReliabilityPolicy
from std_msgs.msg import Float64

from conftest import DEMO_INSTRUCTION, INBOX, TINY, Harness, demo_frames


class Lifecycle:
    def __init__(self, h, fqn="/gated_vla_node"):
        self.h = h
        self.events = []
        node = h.node
        self.change = node.create_client(ChangeState, fqn + "/change_state")
        self.get = node.create_client(GetState, fqn + "/get_state")
        self.transitions = node.create_client(GetAvailableTransitions, fqn + "/get_available_transitions")
        node.create_subscription(TransitionEvent, fqn + "/transition_event", h._on(self.events), INBOX)
        h.wait_matched()
        assert h.spin_until(lambda: all(c.service_is_ready() for c in (self.change, self.get, self.transitions)), 20)
        assert h.spin_until(lambda: node.count_publishers(fqn + "/transition_event") > 0, 10)

    def state(self):
        return self.h.call(self.get.call_async(GetState.Request())).current_state.id

    def set(self, transition_id, timeout=60.0):
        request = ChangeState.Request()
        request.transition.id = transition_id
        return self.h.call(self.change.call_async(request), timeout).success

    def available(self):
        response = self.h.call(self.transitions.call_async(GetAvailableTransitions.Request()))
        return sorted(t.transition.id for t in response.available_transitions)


def acts(h, timeout=3.0):
    """Whether a frame published now gets an Action."""
    msg = Harness.image(demo_frames()[0], time.time_ns())
    h.image_pub.publish(msg)
    return h.wait_for(h.actions, Harness.stamp_of(msg), timeout)


def test_transitions_load_run_stop_and_free_the_policy(start_node, harness):
    node = start_node(autostart=False)
    h = harness()
    lc = Lifecycle(h)
    assert lc.state() == State.PRIMARY_STATE_UNCONFIGURED
    assert lc.available() == [Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_UNCONFIGURED_SHUTDOWN]
    assert h.spin_until(lambda: h.image_pub.get_subscription_count() > 0, 10)
    h.instruct()
    assert acts(h, 1.0) is None, "unconfigured: no model, no action"
    assert not lc.set(Transition.TRANSITION_ACTIVATE), "activate is not available yet"

    assert lc.set(Transition.TRANSITION_CONFIGURE)
    assert lc.state() == State.PRIMARY_STATE_INACTIVE
    assert acts(h, 1.0) is None, "inactive: loaded, not running"
    assert lc.set(Transition.TRANSITION_ACTIVATE)
    assert lc.state() == State.PRIMARY_STATE_ACTIVE
    h.instruct()
    got = acts(h)
    assert got is not None, "active: frames act"
    first_episode = got[1].episode
    kv = h.last_diagnostics(time.time_ns())
    assert kv["lifecycle_state"] == "active", kv

    assert lc.set(Transition.TRANSITION_DEACTIVATE)
    assert acts(h, 1.0) is None, "deactivated: no command"
    assert lc.set(Transition.TRANSITION_ACTIVATE)
    # The instruction was sent once: the task outlives the lifecycle, the cache does not.
    got = acts(h)
    assert got is not None, "reactivated: the instruction sent before still acts"
    assert got[1].step == 0 and got[1].episode == first_episode + 1, "the cache was dropped, the episode count kept"

    # A cleanup frees the model, not the task.
    for t in (Transition.TRANSITION_DEACTIVATE, Transition.TRANSITION_CLEANUP, Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
        assert lc.set(t), t
    assert acts(h) is not None, "after cleanup and configure the instruction still acts"
    kv = h.last_diagnostics(time.time_ns())
    assert kv["instruction"] == DEMO_INSTRUCTION and kv["frames_without_instruction"] == "0", kv

    assert lc.set(Transition.TRANSITION_DEACTIVATE) and lc.set(Transition.TRANSITION_CLEANUP)
    assert lc.state() == State.PRIMARY_STATE_UNCONFIGURED
    assert lc.set(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
    assert lc.state() == State.PRIMARY_STATE_FINALIZED and lc.available() == []

    assert h.spin_until(lambda: len(lc.events) >= 22, 5)
    steps = [(m.transition.id, m.start_state.id, m.goal_state.id) for _, m in lc.events]
    assert steps[:2] == [
        (Transition.TRANSITION_CONFIGURE, State.PRIMARY_STATE_UNCONFIGURED, State.TRANSITION_STATE_CONFIGURING),
        (Transition.TRANSITION_ON_CONFIGURE_SUCCESS, State.TRANSITION_STATE_CONFIGURING, State.PRIMARY_STATE_INACTIVE),
    ], steps
    assert steps[-1][2] == State.PRIMARY_STATE_FINALIZED
    assert node.alive()


def test_a_bad_checkpoint_fails_configure_and_the_node_stays_up(start_node, harness, tmp_path):
    node = start_node("-p", f"checkpoint:={tmp_path / 'missing'}", autostart=False)
    h = harness()
    lc = Lifecycle(h)
    assert not lc.set(Transition.TRANSITION_CONFIGURE)
    assert lc.state() == State.PRIMARY_STATE_UNCONFIGURED
    assert node.alive()
    assert "configure failed" in node.text() and "missing" in node.text(), node.text()
    assert h.spin_until(lambda: len(lc.events) >= 2, 5)
    last = lc.events[-1][1]
    assert last.transition.id == Transition.TRANSITION_ON_CONFIGURE_FAILURE
    assert last.goal_state.id == State.PRIMARY_STATE_UNCONFIGURED
    # Configure-time parameters can be fixed while unconfigured; then configure works.
    (ok,) = h.set_params(checkpoint=str(TINY))
    assert ok.successful, ok.reason
    assert lc.set(Transition.TRANSITION_CONFIGURE) and lc.set(Transition.TRANSITION_ACTIVATE)
    (refused,) = h.set_params(checkpoint="/elsewhere")
    assert not refused.successful and "deactivate and clean it up" in refused.reason
    h.instruct()
    assert acts(h) is not None
    assert node.alive()


def test_configure_makes_again_the_subscriptions_and_outputs_whose_parameters_changed(start_node, harness):
    """The subscriptions' QoS and which command outputs exist are configure-time parameters:
    set while unconfigured, made again at cleanup -> configure, no restart."""
    node = start_node("-p", "enable_output:=true", "-p", "watchdog_timeout:=0.0", autostart=False)
    h = harness()
    lc = Lifecycle(h)
    n, grippers = h.node, []
    n.create_subscription(Float64, "/vla/gripper_cmd", h._on(grippers), INBOX)

    def image_subscriptions():
        return [s.qos_profile.reliability for s in n.get_subscriptions_info_by_topic("/camera/image_raw")]

    def cycle(**values):
        assert lc.set(Transition.TRANSITION_DEACTIVATE) and lc.set(Transition.TRANSITION_CLEANUP)
        results = h.set_params(**values)
        assert all(r.successful for r in results), [r.reason for r in results]
        assert lc.set(Transition.TRANSITION_CONFIGURE) and lc.set(Transition.TRANSITION_ACTIVATE)

    assert lc.set(Transition.TRANSITION_CONFIGURE) and lc.set(Transition.TRANSITION_ACTIVATE)
    h.instruct()
    assert acts(h) is not None
    assert n.count_publishers("/vla/gripper_cmd") == 0 and not grippers
    (refused,) = h.set_params(gripper_output=True)
    assert not refused.successful and "deactivate and clean it up" in refused.reason, refused.reason

    cycle(gripper_output=True)
    assert h.spin_until(lambda: n.count_publishers("/vla/gripper_cmd") == 1, 10), "gripper_output made its publisher"
    h.instruct()
    assert acts(h) is not None and h.spin_until(lambda: grippers, 3), "the new publisher sends the gripper value"

    cycle(gripper_output=False, image_qos_reliability="reliable")
    assert h.spin_until(lambda: ReliabilityPolicy.RELIABLE in image_subscriptions(), 10), image_subscriptions()
    h.instruct()
    assert acts(h, 2.0) is None, "a reliable subscription does not hear a best-effort camera"

    cycle(image_qos_reliability="best_effort")
    assert h.spin_until(lambda: image_subscriptions().count(ReliabilityPolicy.BEST_EFFORT) >= 2, 10)
    h.spin_until(lambda: False, 1.0)  # discovery of the new subscription
    h.instruct()
    sent = len(grippers)
    assert acts(h) is not None, "the camera is heard again"
    h.spin_until(lambda: False, 1.0)
    assert len(grippers) == sent, "gripper_output is off: no gripper value"
    text = node.text()
    assert text.count("subscriptions made again") == 2 and text.count("command outputs made again") == 2, text
    assert node.alive()
