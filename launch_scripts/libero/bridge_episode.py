"""One LIBERO episode through the node, two ways:

- lockstep by stamp (default): the frame stamped t goes out, the bridge waits for the
  Action (OpenVLA) or ActionChunk (OpenVLA-OFT: its rows run open loop, as OFT's evaluation
  empties its action queue before the next query) answering stamp t, then steps the env;
  the env's time never runs ahead of the policy, whatever a step costs.
- on the beat (--control-rate HZ, the node's control_rate): the env steps on a wall-clock
  grid at HZ (LIBERO's control runs at 20 Hz), each step with the newest Action the node
  sent since the last one (a held arm, zero deltas and the last gripper, when none came), and
  a frame goes out after every step: a real robot's loop, where a slow step costs motion.

Stamps: the env's sim time plus a per-episode offset (100 s x the episode's number in the
run), so that stamps and /clock only go forward across episodes and every frame's stamp
is unique."""

import time

import numpy as np

from bridge_sim import WAIT_ACTION, WAIT_STEPS, env_action

EPISODE_OFFSET_NS = 100 * 1_000_000_000


class Clocked:
    """Accumulates wall time per part of the loop."""

    def __init__(self):
        self.s = {}
        self.n = {}

    def count(self, what):
        self.n[what] = self.n.get(what, 0) + 1

    def add(self, part, seconds):
        self.s[part] = self.s.get(part, 0.0) + seconds


def _stamp(env, base_ns):
    return base_ns + int(round(env.sim_time * 1e9))


def _publish(link, env, obs, ns, cfg):
    link.observe(ns, env.agentview(obs), env.wrist_image(obs) if cfg.wrist else None,
                 env.proprio(obs) if cfg.proprio else None)


def _step(env, action, clocked):
    r0 = env.render.seconds
    t = time.perf_counter()
    obs, done = env.step(action)
    took = time.perf_counter() - t
    render = env.render.seconds - r0
    clocked.add("render", render)
    clocked.add("physics", took - render)
    return obs, done


def run_lockstep(env, link, k, base_ns, cfg, clocked):
    """Returns (success, reason, env steps, queries: [(stamp, t_sent, t_answer, action rows)])."""
    obs = env.start(k)
    max_t = cfg.max_steps + WAIT_STEPS
    t, queries = 0, []
    while t < max_t:
        if t < WAIT_STEPS:
            obs, _ = _step(env, WAIT_ACTION, clocked)
            link.tick_clock(_stamp(env, base_ns))
            t += 1
            continue
        ns = _stamp(env, base_ns)
        sent = time.perf_counter()
        _publish(link, env, obs, ns, cfg)
        published = time.perf_counter()
        clocked.add("publish", published - sent)
        msg, info = link.wait_answer(ns, cfg.chunk_size > 1, cfg.timeout, lambda o=obs, n=ns: _publish(link, env, o, n, cfg))
        clocked.add("wait", time.perf_counter() - published)
        if msg is None:
            return False, info, t, queries
        rows = np.array(msg.actions).reshape(-1, msg.action_dim) if cfg.chunk_size > 1 else np.array([msg.action])
        queries.append((ns, sent, info, rows))
        for row in rows[: cfg.open_loop]:
            obs, done = _step(env, env_action(row), clocked)
            if done:
                return True, "success", t + 1, queries
            t += 1
            if t >= max_t:
                break
        link.tick_clock(_stamp(env, base_ns))
    return False, "max_steps", t, queries


def run_beat(env, link, k, base_ns, cfg, clocked):
    """On a wall-clock grid at cfg.control_rate. Returns as run_lockstep; queries are the
    Actions applied, with the stamp of the frame each was planned from."""
    obs = env.start(k)
    max_t = cfg.max_steps + WAIT_STEPS
    period = 1.0 / cfg.control_rate
    t, queries, applied = 0, [], 0
    gripper = -1.0
    last_answer = time.perf_counter()
    next_tick = time.perf_counter()
    while t < max_t:
        now = time.perf_counter()
        if now < next_tick:
            link.spin_for(next_tick - now)
            clocked.add("wait", time.perf_counter() - now)
        now = time.perf_counter()
        if now - next_tick > period:
            clocked.count("late_ticks")
        next_tick = max(next_tick + period, now)
        link.spin_for(0.0)
        if t < WAIT_STEPS:
            action = WAIT_ACTION
        else:
            fresh = link.action_log[applied:]
            applied = len(link.action_log)
            if fresh:
                arrival, msg = fresh[-1]
                action = env_action(msg.action)
                gripper = action[6]
                queries.append((int(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec), None, arrival,
                                np.array([msg.action])))
                last_answer = now
            else:
                action = np.array([0.0] * 6 + [gripper])
                clocked.count("held_ticks")
                if now - last_answer > cfg.timeout:
                    return False, f"timeout: no Action within {cfg.timeout:g} s on the beat", t, queries
        obs, done = _step(env, action, clocked)
        if t >= WAIT_STEPS and done:
            return True, "success", t + 1, queries
        t += 1
        if t >= WAIT_STEPS:
            sent = time.perf_counter()
            _publish(link, env, obs, _stamp(env, base_ns), cfg)
            clocked.add("publish", time.perf_counter() - sent)
        else:
            link.tick_clock(_stamp(env, base_ns))
    return False, "max_steps", t, queries
