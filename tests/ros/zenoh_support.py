"""Hosts on networks that drop multicast, for the Zenoh bridge tests (test_zenoh.py).

`Hosts` makes a network namespace for the node's host and one per robot's host, each joined
to the node's by a veth pair with multicast off (DDS discovery cannot cross it), addresses
10.77.N.1 (node side) / 10.77.N.2 (robot N) that exist only inside them, and loopback with
multicast for each host's own DDS. `Client` is an rclpy harness (conftest.Harness) running in
a robot's namespace as a subprocess, driven from the test by one JSON line a request and one
a reply: `python tests/ros/zenoh_support.py client --domain D` is its other end."""

import argparse
import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# tests/ros/run.sh sets it from launch_scripts/build_zenoh_bridge.sh.
BRIDGE = Path(os.environ.get("GVLA_ZENOH_BRIDGE", Path.home() / ".cache" / "gvla-zenoh-bridge" / "release" / "gvla-zenoh-bridge"))
PORT = 7447
_hosts_made = itertools.count()

if __name__ != "__main__":
    import conftest

    if os.geteuid() != 0:
        raise RuntimeError("the Zenoh tests make network namespaces and veth pairs (ip netns): run them as root")
    if not BRIDGE.exists():
        raise RuntimeError(f"{BRIDGE} is not built: run launch_scripts/build_zenoh_bridge.sh (tests/ros/run.sh does)")


def ip(*args):
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class Hosts:
    """The node's host and `robots` robot hosts, each a network namespace."""

    def __init__(self, robots=1):
        tag = f"{os.getpid() % 100000}{next(_hosts_made)}"
        self.node = f"gvla-node-{tag}"
        self.robots = [f"gvla-r{i}-{tag}" for i in range(1, robots + 1)]
        self.made = []
        for ns in [self.node, *self.robots]:
            ip("netns", "add", ns)
            self.made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up", "multicast", "on")
            ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", "lo")
        for i, robot in enumerate(self.robots, 1):
            near, far = f"gvn{i}-{tag}", f"gvr{i}-{tag}"
            ip("link", "add", near, "netns", self.node, "type", "veth", "peer", "name", far, "netns", robot)
            for ns, dev, addr in ((self.node, near, f"10.77.{i}.1/24"), (robot, far, f"10.77.{i}.2/24")):
                ip("-n", ns, "addr", "add", addr, "dev", dev)
                ip("-n", ns, "link", "set", dev, "up", "multicast", "off")

    def multicast_across(self):
        """The baseline: multicast on the links and routed over them, DDS straight across."""
        for i, robot in enumerate(self.robots, 1):
            tag = self.node.rsplit("-", 1)[1]
            for ns, dev in ((self.node, f"gvn{i}-{tag}"), (robot, f"gvr{i}-{tag}")):
                ip("-n", ns, "link", "set", dev, "multicast", "on")
                ip("-n", ns, "route", "replace", "224.0.0.0/4", "dev", dev)

    @staticmethod
    def node_address(robot_index):
        """The node host's address on robot `robot_index`'s link (1-based)."""
        return f"10.77.{robot_index}.1"

    @staticmethod
    def wrap(ns):
        return ["ip", "netns", "exec", ns]

    def close(self):
        for ns in self.made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


class Bridge:
    """gvla-zenoh-bridge in a host's namespace; its log in a file."""

    def __init__(self, hosts_ns, side, domain, log_path, *args):
        self.log_path = log_path
        self.argv = [*Hosts.wrap(hosts_ns), str(BRIDGE), "--config", str(ROOT / "params" / "zenoh" / f"{side}_host.json5"), *args]
        self.env = dict(os.environ, ROS_DOMAIN_ID=str(domain), RUST_LOG=os.environ.get("GVLA_BRIDGE_LOG", "warn,gvla_zenoh_bridge=info,zenoh_plugin_ros2dds=info"))
        self.proc = None
        self.start()

    def start(self):
        self.started_at = self.log_path.stat().st_size if self.log_path.exists() else 0
        self.log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.argv, stdout=self.log, stderr=subprocess.STDOUT, env=self.env)

    def text(self):
        return self.log_path.read_text(errors="replace")

    def wait_up(self, timeout=30.0):
        """Until the bridge says it is up (a connecting one: it reached its peer)."""
        deadline = time.monotonic() + timeout
        while "gvla-zenoh-bridge up" not in self.text()[self.started_at :]:
            assert self.proc.poll() is None, f"the bridge exited:\n{self.text()}"
            assert time.monotonic() < deadline, f"the bridge is not up:\n{self.text()}"
            time.sleep(0.05)

    def kill(self):
        """As a crash: SIGKILL, no goodbye to its peer."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.log.close()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode


class Client:
    """The test's end of a client in a robot's namespace."""

    def __init__(self, ns, domain, log_path, zenoh_endpoint, node_key):
        self.log = open(log_path, "wb")
        argv = [*Hosts.wrap(ns), sys.executable, __file__, "client", "--domain", str(domain), "--zenoh", zenoh_endpoint,
                "--node-key", node_key]
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True)

    def __call__(self, op, **args):
        self.send(op, **args)
        return self.receive(op)

    def send(self, op, **args):
        """A request, its reply read later with `receive` (two clients at once)."""
        self.proc.stdin.write(json.dumps({"op": op, **args}) + "\n")
        self.proc.stdin.flush()

    def receive(self, op="the request"):
        line = self.proc.stdout.readline()
        assert line, f"the client died during {op}"
        reply = json.loads(line)
        assert "error" not in reply, f"{op}: {reply['error']}"
        return reply

    def close(self):
        if self.proc.poll() is None:
            try:
                self("quit")
            except AssertionError:
                pass
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()


@pytest.fixture
def net(tmp_path, domain):
    """Makes hosts, and starts the node, bridges and clients in them; stops all at the end."""
    made = {"hosts": [], "nodes": [], "bridges": [], "clients": []}

    class Net:
        def hosts(self, robots=1):
            hosts = Hosts(robots)
            made["hosts"].append(hosts)
            return hosts

        def node(self, hosts, *ros_args):
            # The instruction transient-local on both ends: a one-shot message must not race
            # the bridge's route to this node (the bridge keeps it for a reader that comes late).
            args = ["--autostart", "--ros-args", "-p", f"checkpoint:={conftest.TINY}", "-p", "enable_output:=true",
                    "-p", "instruction_qos_durability:=transient_local", *ros_args]
            log = tmp_path / f"node{len(made['nodes'])}.log"
            proc = conftest.NodeProcess(domain, args, log, wrap=Hosts.wrap(hosts.node))
            made["nodes"].append(proc)
            return proc

        def node_bridge(self, hosts):
            listen = [f"tcp/{Hosts.node_address(i)}:{PORT}" for i in range(1, len(hosts.robots) + 1)]
            args = [a for ep in listen for a in ("--listen", ep)]
            return self._bridge(hosts.node, "node", *args)

        def robot_bridge(self, hosts, index, *args):
            connect = f"tcp/{Hosts.node_address(index)}:{PORT}"
            return self._bridge(hosts.robots[index - 1], "robot", "--connect", connect, *args)

        def _bridge(self, ns, side, *args):
            bridge = Bridge(ns, side, domain, tmp_path / f"bridge{len(made['bridges'])}-{side}.log", *args)
            made["bridges"].append(bridge)
            return bridge

        def listener(self, hosts):
            """A client on the node's host: when frames reach it (`listen`)."""
            client = Client(hosts.node, domain, tmp_path / f"listener{len(made['clients'])}.log", "tcp/127.0.0.1:1", "-")
            made["clients"].append(client)
            return client

        def client(self, hosts, index=1, namespace=""):
            """`namespace`: the one the robot's bridge adds (its services' keys on the node's host)."""
            endpoint = f"tcp/{Hosts.node_address(index)}:{PORT}"
            log = tmp_path / f"client{len(made['clients'])}.log"
            client = Client(hosts.robots[index - 1], domain, log, endpoint, namespace.strip("/") + "/gated_vla_node" if namespace else "gated_vla_node")
            made["clients"].append(client)
            return client

    yield Net()
    for client in made["clients"]:
        client.close()
    for node in made["nodes"]:
        node.stop()
    for bridge in made["bridges"]:
        bridge.stop()
    for hosts in made["hosts"]:
        hosts.close()



# --- the client's side, in the robot's namespace -------------------------------------------


class ZenohServices:
    """The node's services called as Zenoh queries on its host's bridge, the request and
    the reply in CDR as rclpy serializes them. zenoh-bridge-ros2dds carries services in
    Cyclone DDS's layout (the request id in the payload): rmw_cyclonedds clients and Zenoh
    clients reach them; rclpy on Fast DDS (the only RMW of the PyPI wheels) does not."""

    def __init__(self, endpoint):
        self.endpoint = endpoint
        self.session = None

    def ask(self, key, request, timeout=10.0):
        """A query in flight: its reply handler (`try_recv` / `recv`)."""
        import zenoh
        from rclpy.serialization import serialize_message

        if self.session is None:  # opened at first use: the bridge may come up after the client
            conf = zenoh.Config()
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
            conf.insert_json5("scouting/multicast/enabled", "false")
            self.session = zenoh.open(conf)
        return self.session.get(key, payload=serialize_message(request), timeout=timeout)

    @staticmethod
    def answer(replies, response_type):
        from rclpy.serialization import deserialize_message

        reply = replies.recv()
        if reply.ok is None:
            raise RuntimeError(f"error reply: {reply.err.payload.to_bytes()!r}")
        return deserialize_message(reply.ok.payload.to_bytes(), response_type)

    def call(self, key, request, response_type, timeout=10.0):
        return self.answer(self.ask(key, request, timeout), response_type)

    def close(self):
        if self.session is not None:
            self.session.close()


def serve(domain, zenoh_endpoint, node_key):
    sys.path.insert(0, str(Path(__file__).parent))
    import uuid

    import numpy as np
    from conftest import DEMO_INSTRUCTION, RELIABLE, Harness, demo_frames
    from gated_vla_msgs.action import RunPolicy
    from lifecycle_msgs.srv import ChangeState, GetState
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParameters
    from rclpy.qos import DurabilityPolicy, QoSProfile, qos_profile_sensor_data
    from sensor_msgs.msg import Image
    from std_msgs.msg import String
    from unique_identifier_msgs.msg import UUID

    LATCHED = QoSProfile(depth=1, reliability=RELIABLE.reliability, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    h = Harness(domain)
    # Transient-local, as a robot's launch would publish it: a node (re)started later gets it.
    h.node.destroy_publisher(h.instruction_pub)
    h.instruction_pub = h.node.create_publisher(String, "/vla/instruction", LATCHED)
    services = ZenohServices(zenoh_endpoint)
    frames = demo_frames()

    def discovered(timeout):
        return h.spin_until(
            lambda: h.image_pub.get_subscription_count() > 0
            and h.instruction_pub.get_subscription_count() > 0
            and h.node.count_publishers("/vla/action") > 0
            and h.node.count_publishers("/vla/cache_diagnostics") > 0,
            timeout,
        )

    def pump(cond, timeout):
        """Spins until `cond`, a freshly stamped frame every 0.1 s; the seconds it took."""
        start, last = time.monotonic(), 0.0

        def step():
            nonlocal last
            if time.monotonic() - last > 0.1:
                last = time.monotonic()
                h.image_pub.publish(Harness.image(frames[0], time.time_ns()))
            return cond()

        return time.monotonic() - start if h.spin_until(step, timeout) else None

    def frames_op(req):
        """The fixture frames, each to its Action, in a fresh episode: first frames until one
        is answered (the bridges' routes settled, nothing of the episode lost), then ~/reset."""
        from std_srvs.srv import Trigger

        assert pump(lambda: bool(h.actions), 30.0) is not None, "no Action through the bridges"
        assert services.call(f"{node_key}/reset", Trigger.Request(), Trigger.Response).success
        h.spin_until(lambda: False, 0.3)
        h.actions.clear()
        h.cache.clear()
        out = []
        for i, rgb in enumerate(frames):
            msg = Harness.image(rgb, time.time_ns(), frame_id=f"cam{i}")
            _, action = h.send_and_wait(msg)
            _, diag = h.wait_for(h.cache, Harness.stamp_of(msg))
            out.append({"token_ids": [int(t) for t in action.token_ids], "action": [float(a) for a in action.action],
                        "step": int(action.step), "frame_id": action.header.frame_id, "mode": diag.mode,
                        "margin": float(diag.margin), "cache_state": diag.cache_state,
                        "reused_patches": int(diag.reused_patches)})
        return {"actions": out}

    def latency_op(req):
        """`n` frames of `width` x `height` rgb8 at `hz`: each one's time to its Action."""
        y, x = np.mgrid[0 : req["height"], 0 : req["width"]]
        rgb = np.stack([x % 256, y % 256, (x + y) % 256], axis=-1).astype(np.uint8)
        h.actions.clear()
        h.cache.clear()
        for _ in range(req["n"]):
            h.image_pub.publish(Harness.image(rgb, time.time_ns()))
            h.spin_until(lambda: False, 1.0 / req["hz"])
        h.spin_until(lambda: False, 1.0)
        got = {Harness.stamp_of(m): t for t, m in h.actions}
        steps = {Harness.stamp_of(m): float(m.latency_ms) for _, m in h.cache}
        # JSON keys are strings: stamps as ints come back through `int`.
        return {"round_trip_ms": {str(s): (t - s) * 1e-6 for s, t in got.items()},
                "step_ms": {str(s): v for s, v in steps.items()}, "sent": req["n"]}

    def listen_op(req):
        """Each camera frame's stamp and arrival (ns) over `seconds`."""
        arrivals = []
        h.node.create_subscription(Image, "/camera/image_raw", lambda m: arrivals.append((Harness.stamp_of(m), time.time_ns())),
                                   qos_profile_sensor_data)
        h.spin_until(lambda: False, req["seconds"])
        return {"arrivals": arrivals}

    def set_param_op(req):
        value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(req["value"]))
        request = SetParameters.Request(parameters=[Parameter(name=req["name"], value=value)])
        result = services.call(f"{node_key}/set_parameters", request, SetParameters.Response).results[0]
        return {"successful": bool(result.successful), "reason": result.reason}

    def get_param_op(req):
        request = GetParameters.Request(names=[req["name"]])
        value = services.call(f"{node_key}/get_parameters", request, GetParameters.Response).values[0]
        return {"value": float(value.double_value)}

    def lifecycle_op(req):
        request = ChangeState.Request()
        request.transition.id = req["transition"]
        ok = services.call(f"{node_key}/change_state", request, ChangeState.Response, 60.0).success
        state = services.call(f"{node_key}/get_state", GetState.Request(), GetState.Response).current_state.label
        return {"success": bool(ok), "state": state}

    def run_policy_op(req):
        goal_id = UUID(uuid=list(uuid.uuid4().bytes))
        send = RunPolicy.Impl.SendGoalService.Request(
            goal_id=goal_id, goal=RunPolicy.Goal(instruction=DEMO_INSTRUCTION, max_steps=req["max_steps"]))
        accepted = services.call(f"{node_key}/run_policy/_action/send_goal", send, RunPolicy.Impl.SendGoalService.Response).accepted
        pending = services.ask(f"{node_key}/run_policy/_action/get_result",
                               RunPolicy.Impl.GetResultService.Request(goal_id=goal_id), timeout=30.0)
        got = []
        pump(lambda: got.append(pending.try_recv()) or got[-1] is not None, 30.0)
        from rclpy.serialization import deserialize_message

        reply = got[-1]
        assert reply is not None and reply.ok is not None, "no RunPolicy result"
        res = deserialize_message(reply.ok.payload.to_bytes(), RunPolicy.Impl.GetResultService.Response).result
        return {"accepted": bool(accepted), "outcome": int(res.outcome), "steps": int(res.steps)}

    ops = {
        "discover": lambda r: {"found": discovered(r["timeout"])},
        "instruct": lambda r: (h.instruct(), {})[1],
        "frames": frames_op,
        "latency": latency_op,
        "listen": listen_op,
        "until_action": lambda r: (h.actions.clear(), {"seconds": pump(lambda: bool(h.actions), r["timeout"])})[1],
        "set_param": set_param_op,
        "get_param": get_param_op,
        "lifecycle": lifecycle_op,
        "run_policy": run_policy_op,
        "diagnostics": lambda r: {"values": h.last_diagnostics(time.time_ns(), r.get("timeout", 5.0))},
    }
    for line in sys.stdin:
        req = json.loads(line)
        if req["op"] == "quit":
            print(json.dumps({}), flush=True)
            break
        try:
            reply = ops[req["op"]](req)
        except Exception as e:  # the test prints it: a failed request is not a dead client
            reply = {"error": f"{type(e).__name__}: {e}"}
        print(json.dumps(reply), flush=True)
    services.close()
    h.close()


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("role", choices=["client"])
    parser.add_argument("--domain", type=int, required=True)
    parser.add_argument("--zenoh", required=True, help="the node host's bridge, e.g. tcp/10.77.1.1:7447")
    parser.add_argument("--node-key", required=True, help="the node's name as a Zenoh key, e.g. robot1/gated_vla_node")
    a = parser.parse_args()
    serve(a.domain, a.zenoh, a.node_key)
