"""A client's first call is answered at once: from a fresh participant, readiness polled every
millisecond and the request sent the moment the service is discovered, as rclcpp's
wait_for_service and a lifecycle manager do. Before the RustDDS fix (third_party/PATCHES.md)
each such call waited for Fast DDS's 3 s heartbeat period.

GATED_VLA_FIRST_CALL_ROUNDS sets the rounds per service (default 5); the figures are
printed, p50 and p99 per service."""

import os
import time

import pytest
import rclpy
from rclpy.action import ActionClient
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

from action_msgs.srv import CancelGoal
from gated_vla_msgs.action import RunPolicy
from lifecycle_msgs.srv import GetState
from rcl_interfaces.srv import GetParameters
from std_srvs.srv import Trigger

NODE = "/gated_vla_node"
ROUNDS = int(os.environ.get("GATED_VLA_FIRST_CALL_ROUNDS", "5"))
BOUND_MS = 100.0


class Fresh:
    """A new rclpy context, node and executor: a participant the node has never seen."""

    def __init__(self, domain):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("first_caller", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)

    def poll_until(self, cond, timeout=20.0):
        """Polls `cond` every millisecond, spinning in between."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return True
            self.executor.spin_once(timeout_sec=0.001)
        return False

    def timed(self, future, timeout=10.0):
        """Milliseconds until `future` is done (spinning without sleeping)."""
        t0 = time.perf_counter()
        assert self.poll_until(future.done, timeout), "no answer"
        return (time.perf_counter() - t0) * 1e3, future.result()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def service_call(srv_type, name, request):
    def call(fresh):
        client = fresh.node.create_client(srv_type, NODE + name)
        assert fresh.poll_until(client.service_is_ready), f"{name} not discovered"
        ms, response = fresh.timed(client.call_async(request))
        assert response is not None
        return ms

    return call


def goal_call(fresh):
    client = ActionClient(fresh.node, RunPolicy, NODE + "/run_policy")
    assert fresh.poll_until(client.server_is_ready), "RunPolicy not discovered"
    ms, handle = fresh.timed(client.send_goal_async(RunPolicy.Goal(instruction="pick up the red block")))
    assert handle.accepted
    # Ends the goal, so that the next round's goal starts fresh.
    fresh.timed(handle.cancel_goal_async())
    return ms


def result_call(fresh):
    """A fresh participant's first result request, sent the moment its goal is accepted,
    then the goal canceled: the result goes out when both the goal has ended and the
    request is in, so a late request shows as a late result (timed from the request)."""
    client = ActionClient(fresh.node, RunPolicy, NODE + "/run_policy")
    assert fresh.poll_until(client.server_is_ready), "RunPolicy not discovered"
    _, handle = fresh.timed(client.send_goal_async(RunPolicy.Goal(instruction="pick up the red block")))
    assert handle.accepted
    t0 = time.perf_counter()
    result = handle.get_result_async()
    handle.cancel_goal_async()
    assert fresh.poll_until(result.done, 10.0), "no result"
    return (time.perf_counter() - t0) * 1e3


CALLS = {
    "~/get_parameters": service_call(GetParameters, "/get_parameters", GetParameters.Request(names=["margin_threshold"])),
    "~/get_state": service_call(GetState, "/get_state", GetState.Request()),
    "~/reset": service_call(Trigger, "/reset", Trigger.Request()),
    # Cancel-all (zero goal id and stamp) is answered whether or not a goal runs.
    "run_policy cancel": service_call(CancelGoal, "/run_policy/_action/cancel_goal", CancelGoal.Request()),
    "run_policy goal": goal_call,
    "run_policy result": result_call,
}


def percentile(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(q / 100 * (len(xs) - 1)))]


@pytest.mark.parametrize("service", list(CALLS))
def test_a_first_call_from_a_fresh_participant_is_answered_at_once(start_node, domain, service):
    start_node()
    times = []
    for _ in range(ROUNDS):
        fresh = Fresh(domain)
        try:
            times.append(CALLS[service](fresh))
        finally:
            fresh.close()
    p50, p99 = percentile(times, 50), percentile(times, 99)
    print(f"\nfirst call {service}: p50 {p50:.1f} ms, p99 {p99:.1f} ms over {ROUNDS} fresh participants")
    assert p99 < BOUND_MS, f"{service}: first calls took {[round(t) for t in times]} ms"
