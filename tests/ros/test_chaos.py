"""A chaos soak: two robots through one process, both cameras streaming, while the test, at
random but seeded, disturbs one robot at a time: restarts its camera publisher, changes its
instruction, cycles its lifecycle (deactivate/activate, deactivate/cleanup/configure/
activate), sets valid and invalid parameters, sends malformed and oversize frames, kills an
rclpy RunPolicy client mid-goal and starts another, pauses its camera past the watchdog.

Checked: every frame sent is received (a RELIABLE image QoS: no DDS loss to excuse) and
ends in exactly one of the robot's counters; no Action answers another robot's frame, a
frame that could not be used, or a frame sent while the robot was inactive; after each
disturbance the robot answers within RECOVERY_S of its next valid frame; the node's RSS and
thread count stay flat after warm-up; and a watchdog thread dumps the node's thread stacks
(gdb) and fails the test if a robot that should answer stays silent for STALL_S.

GATED_VLA_CHAOS_SECONDS: the soak's length (default 60, CI; the long form: 600).
GATED_VLA_CHAOS_SEED: the seed (default: a random one, printed)."""

import os
import random
import subprocess
import sys
import threading
import time
from collections import Counter, defaultdict

import numpy as np
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
from rclpy.duration import Duration
from rclpy.parameter import Parameter, parameter_value_to_python
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import String

from conftest import DEMO_INSTRUCTION, RELIABLE, Harness, demo_frames
from test_fleet import FATES, robots_param, wait_all_ready
from chaos_support import (
    CHAOS_SECONDS,
    ROBOTS,
    FPS,
    WATCHDOG_S,
    MAX_PIXELS,
    RECOVERY_S,
    STALL_S,
    INSTRUCTIONS,
    GOAL_INSTRUCTIONS,
    VALID_KINDS,
    MALFORMED,
    OVERSIZE,
    DISTURBANCES,
    VALID_PARAMS,
    CONTROL_RATES,
    INVALID_PARAMS,
    CLIENT,
    proc_status,
    thread_stacks,
    percentile,
    encoded,
    Recovery,
    Robot,
)


class Soak:
    def __init__(self, node, robots, rng):
        self.node, self.robots, self.rng = node, robots, rng
        # The frames' kinds draw from their own generator: how many frames go out depends on
        # the machine's speed, and the schedule of disturbances must not.
        self.frames_rng = random.Random(rng.random())
        rgb = demo_frames()
        self.rgb = rgb
        self.jpegs = [encoded(f, "JPEG") for f in rgb]
        big = np.full((480, 640, 3), 90, np.uint8)
        self.big_raw = Harness.image(big, 0)
        self.big_png = encoded(big, "PNG")
        self.samples = []  # (seconds into the soak, RSS KiB, threads)
        self.next_sample = 0.0
        self.t0 = time.monotonic()
        self.errors = []
        self.recoveries = defaultdict(list)
        self.disturbances = Counter()
        self.bad_sent = Counter()
        self.params_set = Counter()
        self.heartbeat = time.monotonic()
        self.stalled = None  # the watchdog's report
        self.stop = threading.Event()
        self.dumping = threading.Lock()
        self.watchdog = threading.Thread(target=self._watch, daemon=True)

    # --- the stream and the loop everything waits in ------------------------------------

    def frame(self, r, kind):
        ns = max(time.time_ns() // 10 * 10 + r.idx, r.last_stamp + 10)
        r.last_stamp = ns
        frame_id = f"{r.name.strip('/')}/{len(r.sent)}"
        rgb = self.rgb[len(r.sent) % len(self.rgb)]
        if kind in ("raw", "bad_encoding", "wrong_step", "wrong_size", "truncated"):
            msg = Harness.image(rgb, ns, frame_id=frame_id)
            if kind == "bad_encoding":
                msg.encoding = "nv12"
            elif kind == "wrong_step":
                msg.step = msg.width * 3 - 7
            elif kind == "wrong_size":
                msg.height += 16
            elif kind == "truncated":
                msg.data = msg.data[: len(msg.data) // 3]
            pub = r.h.image_pub
        elif kind == "oversize_raw":
            msg = self.big_raw
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
            msg.header.frame_id = frame_id
            pub = r.h.image_pub
        else:
            data = {
                "jpeg": lambda: self.jpegs[len(r.sent) % len(self.jpegs)],
                "corrupt_jpeg": lambda: self.jpegs[0][: len(self.jpegs[0]) // 2],
                "oversize_png": lambda: self.big_png,
            }[kind]()
            msg = Harness.compressed(data, "png" if kind == "oversize_png" else "jpeg", ns, frame_id)
            pub = r.h.compressed_pub
        pub.publish(msg)
        r.sent[ns] = (kind, r.state, frame_id)
        if kind not in VALID_KINDS:
            self.bad_sent[kind] += 1
        elif r.recovering is not None and r.recovering.first is None:
            r.recovering.first = (ns, time.time_ns())

    def pump(self, cond=None, timeout=10.0):
        """Streams both cameras, samples the node, spins, checks every Action, until `cond`
        (None: for `timeout`); whether `cond` held."""
        deadline = time.monotonic() + timeout
        while True:
            if self.stalled is not None:
                raise AssertionError(self.stalled)
            now = time.monotonic()
            self.heartbeat = now
            for r in self.robots:
                if r.camera_on and now >= r.next_frame:
                    kind = r.queue.pop(0) if r.queue else self.frames_rng.choice(["raw"] * 4 + ["jpeg"])
                    self.frame(r, kind)
                    r.next_frame = max(r.next_frame + 1 / FPS, now)
            if now >= self.next_sample:
                assert self.node.alive(), f"the node died:\n{self.node.text()[-5000:]}"
                self.samples.append((now - self.t0, *proc_status(self.node.proc.pid)))
                self.next_sample = now + 1.0
            for r in self.robots:
                r.h.executor.spin_once(timeout_sec=0.002)
            self.check_actions()
            if cond is not None and cond():
                return True
            if now >= deadline:
                return cond is None

    def call(self, r, future, what, timeout=60.0):
        assert self.pump(future.done, timeout), f"{r.name}: no answer to {what}"
        return future.result()

    def acked(self, pub, timeout=10.0):
        assert self.pump(lambda: pub.wait_for_all_acked(Duration(nanoseconds=0)), timeout), "not acked"

    def check_actions(self):
        for r in self.robots:
            new = r.h.actions[r.seen:]
            r.seen = len(r.h.actions)
            for arrived_ns, a in new:
                stamp = Harness.stamp_of(a)
                sent = r.sent.get(stamp)
                if sent is None or stamp % 10 != r.idx or a.header.frame_id != sent[2]:
                    self.errors.append(f"{r.name}: an Action for a frame it was not sent: {stamp} {a.header.frame_id!r}")
                    continue
                kind, state, _ = sent
                if kind not in VALID_KINDS:
                    self.errors.append(f"{r.name}: an Action for a {kind} frame ({stamp})")
                if state == "inactive":
                    self.errors.append(f"{r.name}: an Action for a frame sent while inactive ({stamp})")
                r.last_answer = time.monotonic()
                r.answers.append(r.last_answer)
                rec = r.recovering
                if rec is not None and rec.first is not None and stamp >= rec.first[0]:
                    rec.seconds = (arrived_ns - rec.first[1]) / 1e9
                    rec.action = a
                    r.recovering = None

    # --- the deadlock watchdog -----------------------------------------------------------

    def _watch(self):
        while not self.stop.wait(0.5):
            now = time.monotonic()
            silent = [r.name for r in self.robots if not r.quiet and now - r.last_answer > STALL_S]
            stuck = now - self.heartbeat > 3 * STALL_S
            if not silent and not stuck:
                continue
            why = (f"{', '.join(silent)} answered no frame for {STALL_S} s" if silent
                   else f"the test's loop is stuck for {3 * STALL_S} s")
            self.fail_with_stacks(why)
            if stuck:  # the main thread cannot see the flag: interrupt it
                import _thread

                _thread.interrupt_main()
            return

    def fail_with_stacks(self, why):
        if not self.dumping.acquire(blocking=False):
            while self.stalled is None:  # the other thread is dumping
                time.sleep(0.1)
            return
        stacks = thread_stacks(self.node.proc.pid)
        report = f"DEADLOCK? {why}\n--- node thread stacks ---\n{stacks}\n--- node log (tail) ---\n{self.node.text()[-8000:]}"
        print(report, flush=True)
        self.stalled = report

    # --- recovery --------------------------------------------------------------------------

    def recover(self, r, kind, episode_before=None, cold=False):
        """The robot answers its next valid frame: how long after it was sent; with
        `episode_before`, from a later episode; `cold`: at step 0 (the cache was dropped)."""
        rec = Recovery(kind)
        r.recovering = rec
        r.camera_on = True
        r.unhush()
        if not self.pump(lambda: rec.seconds is not None, STALL_S + 10):
            self.fail_with_stacks(f"{r.name} did not answer within {STALL_S + 10} s after {kind}")
            raise AssertionError(self.stalled)
        self.recoveries[kind].append(rec.seconds)
        if rec.seconds > RECOVERY_S:
            self.errors.append(f"{r.name}: answered {rec.seconds:.2f} s after its first valid frame after {kind}")
        a = rec.action
        if episode_before is not None and a.episode <= episode_before or cold and a.step != 0:
            self.errors.append(f"{r.name}: after {kind} the first answer is episode {a.episode} step "
                               f"{a.step} (episode {episode_before} before)")

    def instruct(self, r, text):
        """The instruction reaches the node before the robot's next frame: topics are not
        ordered with one another, so its camera waits a moment after the ack (as
        Harness.instruct does)."""
        r.camera_on = False
        r.h.instruction_pub.publish(String(data=text))
        self.acked(r.h.instruction_pub)
        self.pump(None, 0.1)
        r.instruction = text

    def diagnostics(self, r, after_ns):
        """The robot's /diagnostics key/values, the first published after `after_ns`."""
        ours = lambda: [m for t, m in r.h.diagnostics if t > after_ns and m.status[0].hardware_id == r.fqn]
        assert self.pump(lambda: bool(ours()), 10), f"no /diagnostics from {r.fqn}"
        return {kv.key: kv.value for kv in ours()[0].status[0].values}

    # --- the disturbances ------------------------------------------------------------------

    def transition(self, r, *ids):
        for t in ids:
            r.state = "transition"
            request = ChangeState.Request()
            request.transition.id = t
            ok = self.call(r, r.change.call_async(request), f"transition {t}").success
            assert ok, f"{r.name}: transition {t} failed:\n{self.node.text()[-5000:]}"
            r.state = "active" if t == Transition.TRANSITION_ACTIVATE else "inactive"
            if r.state == "inactive":
                self.pump(None, self.rng.uniform(0.1, 0.8))

    def lifecycle(self, r, ids):
        *before, activate = ids
        self.transition(r, *before)
        # Every frame sent while inactive has reached the node before it activates.
        r.camera_on = False
        self.acked(r.h.image_pub)
        self.acked(r.h.compressed_pub)
        self.pump(None, 0.2)
        self.transition(r, activate)

    def camera_restart(self, r):
        h = r.h
        self.acked(h.image_pub)
        self.acked(h.compressed_pub)
        r.camera_on = False
        h.node.destroy_publisher(h.image_pub)
        h.node.destroy_publisher(h.compressed_pub)
        self.pump(None, self.rng.uniform(0.1, 1.0))
        h.image_pub = h.node.create_publisher(Image, h.image_topic, RELIABLE)
        h.compressed_pub = h.node.create_publisher(CompressedImage, h.image_topic + "/compressed", RELIABLE)
        matched = lambda: h.image_pub.get_subscription_count() > 0 and h.compressed_pub.get_subscription_count() > 0
        assert self.pump(matched, 20), f"{r.name}: the new camera publishers were not matched"

    def set_params(self, r, values):
        future = r.h.params.set_parameters([Parameter(k, value=v) for k, v in values.items()])
        return self.call(r, future, f"set {values}").results

    def get_param(self, r, name):
        (value,) = self.call(r, r.h.params.get_parameters([name]), f"get {name}").values
        return parameter_value_to_python(value)

    def param_valid(self, r):
        names = self.rng.sample(sorted(VALID_PARAMS), self.rng.randint(1, 2))
        values = {n: self.rng.choice(VALID_PARAMS[n]) for n in names}
        if self.rng.random() < 0.5:
            values["control_rate"] = self.rng.choice(CONTROL_RATES)
        for result in self.set_params(r, values):
            assert result.successful, f"{r.name}: {values} refused: {result.reason}"
        r.params.update(values)
        self.params_set.update(f"{n}={v}" for n, v in values.items())
        for n, v in values.items():
            assert self.get_param(r, n) == v, (r.name, n, v)

    def param_invalid(self, r):
        name, value, reason = self.rng.choice(INVALID_PARAMS)
        before = self.get_param(r, name)
        (result,) = self.set_params(r, {name: value})
        assert not result.successful, f"{r.name}: {name}={value!r} accepted"
        assert reason in result.reason, f"{r.name}: {name}={value!r} refused with {result.reason!r}"
        assert self.get_param(r, name) == before, f"{r.name}: a refused {name} changed it"

    def client(self, r, tmp, instruction, max_steps, max_duration):
        log = tmp / f"client{sum(self.disturbances.values())}_{r.idx}_{time.monotonic_ns()}.log"
        out = open(log, "w")
        proc = subprocess.Popen(
            [sys.executable, "-c", CLIENT, r.fqn + "/run_policy", instruction, str(max_steps), str(max_duration)],
            stdout=out, stderr=subprocess.STDOUT, env=dict(os.environ, ROS_DOMAIN_ID=str(self.domain)),
        )
        out.close()
        return proc, log

    def client_kill(self, r, tmp):
        """A client's goal runs; the client is SIGKILLed mid-goal; another client's goal
        preempts the orphan and runs to max_steps; the topic instruction then brings the
        robot back (a goal's end stops the task)."""
        first, log = self.client(r, tmp, self.rng.choice(GOAL_INSTRUCTIONS), 0, 60.0)
        steps = self.rng.randint(1, 4)
        feedback = lambda: log.read_text().count("feedback") >= steps
        try:
            ok = self.pump(lambda: feedback() or first.poll() is not None, 60)
            assert ok and first.poll() is None, f"{r.name}: the first client got no feedback: {log.read_text()}"
        finally:
            first.kill()
            first.wait()
        self.pump(None, self.rng.uniform(0.0, 1.0))
        second, log2 = self.client(r, tmp, self.rng.choice(GOAL_INSTRUCTIONS), 3, 0.0)
        try:
            assert self.pump(lambda: second.poll() is not None, 90), f"{r.name}: the second client: {log2.read_text()}"
        finally:
            second.kill()
            second.wait()
        text = log2.read_text()
        result = [line.split() for line in text.splitlines() if line.startswith("result ")]
        # STATUS_ABORTED (6), outcome MAX_STEPS, 3 steps.
        from gated_vla_msgs.action import RunPolicy

        assert result and result[0][1:4] == ["6", str(RunPolicy.Result.MAX_STEPS), "3"], f"{r.name}: {text}"
        # The goal's end dropped the task: the controller tells it again.
        self.instruct(r, r.instruction or DEMO_INSTRUCTION)

    def camera_pause(self, r):
        before = int(self.diagnostics(r, time.time_ns())["watchdog_stops"])
        r.camera_on = False
        timeout = r.params.get("watchdog_timeout", WATCHDOG_S)
        self.pump(None, timeout * self.rng.uniform(2.0, 4.0))
        return before

    def disturb(self, kind, r, tmp):
        self.disturbances[kind] += 1
        r.hush()
        # A new instruction starts a new episode (a frame sent before it may still open it:
        # the check is on the episode, not on step 0); an activation too, its cache dropped
        # (step 0). A configure builds a new engine: its episodes count from 0 again.
        episode = r.h.actions[-1][1].episode if r.h.actions else -1
        new_episode = cold = False
        if kind == "camera_restart":
            self.camera_restart(r)
        elif kind == "instruction":
            self.instruct(r, self.rng.choice([i for i in INSTRUCTIONS if i != r.instruction]))
            new_episode = True
        elif kind == "reactivate":
            self.lifecycle(r, [Transition.TRANSITION_DEACTIVATE, Transition.TRANSITION_ACTIVATE])
            new_episode = cold = True
        elif kind == "reconfigure":
            self.lifecycle(r, [Transition.TRANSITION_DEACTIVATE, Transition.TRANSITION_CLEANUP,
                               Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE])
            cold = True
        elif kind == "param_valid":
            self.param_valid(r)
        elif kind == "param_invalid":
            self.param_invalid(r)
        elif kind in ("malformed", "oversize"):
            kinds = MALFORMED if kind == "malformed" else OVERSIZE
            r.queue = [self.rng.choice(kinds) for _ in range(self.rng.randint(1, 3))]
            assert self.pump(lambda: not r.queue, 10)
        elif kind == "client_kill":
            self.client_kill(r, tmp)
        elif kind == "camera_pause":
            before = self.camera_pause(r)
        self.recover(r, kind, episode if new_episode else None, cold)
        if kind == "camera_pause":
            after = int(self.diagnostics(r, time.time_ns())["watchdog_stops"])
            if after <= before:
                self.errors.append(f"{r.name}: the camera paused past watchdog_timeout, watchdog_stops {before} -> {after}")


def test_chaos_soak(start_node, harness, domain, tmp_path):
    seed = int(os.environ.get("GATED_VLA_CHAOS_SEED", str(random.SystemRandom().randrange(1 << 31))))
    print(f"\nchaos soak: seed {seed} (GATED_VLA_CHAOS_SEED={seed} repeats it), {CHAOS_SECONDS:.0f} s", flush=True)
    rng = random.Random(seed)
    node = start_node(
        "-p", robots_param(ROBOTS), "-p", "image_qos_reliability:=reliable", "-p", "image_qos_depth:=10",
        "-p", f"max_image_pixels:={MAX_PIXELS}", "-p", f"watchdog_timeout:={WATCHDOG_S}",
        "-p", "stale_image_timeout:=3.0", wait=False,
    )
    wait_all_ready(node, len(ROBOTS))
    robots = [Robot(i, name, harness(robot=name, image_qos=RELIABLE)) for i, name in enumerate(ROBOTS)]
    for r in robots:
        r.h.wait_matched()
        assert r.h.spin_until(r.change.service_is_ready, 20), f"{r.fqn}/change_state"
    soak = Soak(node, robots, rng)
    soak.domain = domain
    soak.watchdog.start()
    try:
        for r, text in zip(robots, INSTRUCTIONS):
            soak.instruct(r, text)
            soak.recover(r, "start")
        soak.recoveries.pop("start")
        soak.t0 = time.monotonic()
        soak.next_sample = 0.0
        # Rounds: every kind of disturbance once in a random order, each to a random robot.
        # Warm-up is the first round: every path has run once.
        warm_t = None
        while time.monotonic() - soak.t0 < CHAOS_SECONDS:
            kinds = list(DISTURBANCES)
            rng.shuffle(kinds)
            for kind in kinds:
                if time.monotonic() - soak.t0 >= CHAOS_SECONDS:
                    break
                r = rng.choice(robots)
                print(f"  {time.monotonic() - soak.t0:6.1f} s  {r.name} {kind}", flush=True)
                soak.disturb(kind, r, tmp_path)
                soak.pump(None, rng.uniform(0.2, 1.0))
            warm_t = warm_t or time.monotonic() - soak.t0
        soak_seconds = time.monotonic() - soak.t0
        soak.samples.append((soak_seconds, *proc_status(node.proc.pid)))
        # The cameras stop; every frame is through its step.
        for r in robots:
            r.camera_on = False
            r.hush()
        for r in robots:
            soak.acked(r.h.image_pub)
            soak.acked(r.h.compressed_pub)
        soak.pump(None, 3.0)
        after = time.time_ns()
        counts = {}
        for r in robots:
            kv = soak.diagnostics(r, after)
            counts[r.name] = {k: int(v) for k, v in kv.items() if k.startswith(("frames_", "steps_", "actions_", "watchdog", "image_pub"))}
        for r in robots:
            c = counts[r.name]
            soak.pump(lambda: len(r.h.actions) >= c["actions_published"], 5)
    finally:
        soak.stop.set()
    report(soak, robots, counts, soak_seconds, warm_t)

    for r in robots:
        c = counts[r.name]
        assert c["frames_received"] == len(r.sent), (r.name, "frames sent", len(r.sent), c)
        assert sum(c[k] for k in FATES) == c["frames_received"], (r.name, "a frame in no counter or in two", c)
        assert len(r.h.actions) == c["actions_published"], (r.name, len(r.h.actions), c)
        bad = sum(1 for kind, _, _ in r.sent.values() if kind not in VALID_KINDS)
        assert c["frames_rejected"] <= bad, (r.name, bad, c)
    assert soak.errors == [], "\n".join(soak.errors)
    # The robot not being disturbed goes on answering at its camera's 5 Hz: a generous bound
    # for a loaded machine (the watchdog's 20 s is the deadlock bound).
    for r in robots:
        assert r.longest_silence() < 5.0, (r.name, "silent while undisturbed", r.longest_silence())
    # Flat after warm-up: RSS within 32 MiB, threads within 4 of the warm figure. The
    # tolerance covers the allocator's arenas reaching their high-water mark (frames of
    # 150 KB and 1 MB, a thread each that allocates), DDS discovery state for each rclpy
    # client process until its participant's lease runs out, and smol's blocking pool (a
    # lifecycle transition's threads, gone after a few seconds idle); a leak per frame (10
    # a second) or per disturbance shows above it within the minute.
    warm = warm_sample(soak.samples, warm_t)
    end = soak.samples[-1]
    assert end[1] - warm[1] < 32 * 1024, ("RSS grew", warm, end)
    assert end[2] <= warm[2] + 4, ("threads grew", warm, end)
    assert node.alive()


def warm_sample(samples, warm_t):
    """The first sample after warm-up (the first round of disturbances)."""
    return next((s for s in samples if s[0] >= warm_t), samples[-1])


def report(soak, robots, counts, seconds, warm_t):
    def at(t):
        return min(soak.samples, key=lambda s: abs(s[0] - t))

    print(f"\nchaos soak: {seconds:.0f} s, {sum(soak.disturbances.values())} disturbances")
    for r in robots:
        kinds = Counter(kind for kind, _, _ in r.sent.values())
        print(f"  {r.name}: frames sent {len(r.sent)} ({dict(kinds)})")
        c = counts[r.name]
        print("    counted: " + ", ".join(f"{k} {c[k]}" for k in ["frames_received", *FATES]))
        print(f"    sum of fates {sum(c[k] for k in FATES)}; actions_published {c['actions_published']}, "
              f"received {len(r.h.actions)}; watchdog_stops {c['watchdog_stops']}, "
              f"image_publishers_lost {c['image_publishers_lost']}; longest silence while "
              f"undisturbed {r.longest_silence():.2f} s")
    print("  disturbances: " + ", ".join(f"{k} {n}" for k, n in sorted(soak.disturbances.items())))
    print("  valid parameters set: " + ", ".join(f"{k} x{n}" for k, n in sorted(soak.params_set.items())))
    print("  recovery (s, first valid frame after -> its answer)   n    p50    p99    max")
    for kind in sorted(soak.recoveries):
        v = soak.recoveries[kind]
        print(f"    {kind:16s} {len(v):36d} {percentile(v, 50):6.3f} {percentile(v, 99):6.3f} {max(v):6.3f}")
    every = [x for v in soak.recoveries.values() for x in v]
    if every:
        print(f"    {'all':16s} {len(every):36d} {percentile(every, 50):6.3f} {percentile(every, 99):6.3f} {max(every):6.3f}")
    warm = warm_sample(soak.samples, warm_t)
    for label, s in [("start", soak.samples[0]), ("warm (round 1)", warm), ("1 min", at(60.0)), ("end", soak.samples[-1])]:
        print(f"  {label:14s} t={s[0]:6.1f} s  RSS {s[1] / 1024:7.1f} MiB  threads {s[2]}")
    every = max(5.0, seconds / 12)
    trend = [at(t) for t in np.arange(0.0, seconds, every)]
    print(f"  RSS MiB every {every:.0f} s: " + " ".join(f"{s[1] / 1024:.0f}" for s in trend))
    print(f"  threads min/max over the soak: {min(s[2] for s in soak.samples)}/{max(s[2] for s in soak.samples)}")
    for e in soak.errors:
        print("  ERROR", e)
