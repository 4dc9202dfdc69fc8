"""LIBERO envs under OpenVLA's evaluation conventions (openvla
`experiments/robot/libero/run_libero_eval.py`), shared by the expert's evaluation and the demo
generator so that demos are recorded exactly as episodes are evaluated.

- Render 256x256; the agentview frame rotated 180 deg (`img[::-1, ::-1]`, the raw render is
  upside down): what the bridge publishes and the node receives.
- `env.seed(0)` once per task env, then per episode `env.reset()` + `set_init_state`; 10 wait
  steps of `[0]*6 + [-1]` before the policy acts; max steps per suite.
- A soft reset (0.25-0.7 s instead of a 5-7 s rebuild) gives the same trajectories as the
  default hard reset once the gripper's remembered action is zeroed.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

NUM_WAIT_STEPS = 10
WAIT_ACTION = [0.0] * 6 + [-1.0]
MAX_STEPS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
RESOLUTION = 256  # OpenVLA's env_img_res


def _libero():
    try:
        from libero.libero import benchmark, get_libero_path
        from libero.libero.envs import OffScreenRenderEnv
    except ImportError as e:
        raise SystemExit(
            f"LIBERO is not importable ({e}); source launch_scripts/libero_venv.sh and run "
            "with $LIBERO_VENV/bin/python"
        ) from e
    return benchmark, get_libero_path, OffScreenRenderEnv


def load_suite(name):
    """The benchmark object of suite `name` (e.g. libero_spatial)."""
    benchmark, _, _ = _libero()
    suites = benchmark.get_benchmark_dict()
    if name not in suites:
        raise SystemExit(f"unknown suite {name!r} (LIBERO's: libero_spatial, libero_object, "
                         "libero_goal, libero_10, ...)")
    return suites[name]()


def bddl_path(task):
    _, get_libero_path, _ = _libero()
    return os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)


def make_env(task, resolution=RESOLUTION, cameras=("agentview",), hard_reset=False):
    """A task's env. `resolution=None`: physics only (no renderer, no camera observations),
    what the expert's evaluation and the start-state sampler use."""
    _, _, OffScreenRenderEnv = _libero()
    kwargs = dict(bddl_file_name=bddl_path(task), hard_reset=hard_reset)
    if resolution is None:
        kwargs.update(has_offscreen_renderer=False, use_camera_obs=False, camera_names=[])
    else:
        kwargs.update(camera_heights=resolution, camera_widths=resolution,
                      camera_names=list(cameras))
    env = OffScreenRenderEnv(**kwargs)
    env.seed(0)
    return env


def fixture_poses(env):
    """Model poses of the fixtures (cabinet, stove, ...): each reset re-places them by ~1 cm /
    2 deg and they are not in the state vector, so a sampled start state carries them."""
    inner = env.env
    out = {}
    for name, fixture in inner.fixtures_dict.items():
        bid = inner.sim.model.body_name2id(fixture.root_body)
        model = inner.sim.model
        out[name] = (model.body_pos[bid].tolist(), model.body_quat[bid].tolist())
    return out


def reset_to(env, state, fixtures=None):
    """`env.reset()` then the start state, as OpenVLA's loop does; `fixtures` (from
    `fixture_poses`) puts the fixtures back where the state was sampled."""
    env.reset()
    if fixtures:
        inner = env.env
        for name, (pos, quat) in fixtures.items():
            bid = inner.sim.model.body_name2id(inner.fixtures_dict[name].root_body)
            inner.sim.model.body_pos[bid] = pos
            inner.sim.model.body_quat[bid] = quat
    obs = env.set_init_state(state)
    # A soft reset keeps the gripper's last action (it is rate-limited): zero it, as a
    # hard reset does.
    for robot in env.env.robots:
        robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
    return obs


def wait(env):
    """OpenVLA's 10 wait steps while the objects drop onto the table."""
    obs, done = None, False
    for _ in range(NUM_WAIT_STEPS):
        obs, _, done, _ = env.step(WAIT_ACTION)
    return obs, done


def agentview(obs):
    """The frame the bridge publishes: agentview rotated 180 deg (a copy, C-contiguous)."""
    return np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])


def quat2axisangle(quat):
    """robosuite's (x, y, z, w) quaternion to axis-angle, as OFT's libero_utils computes it."""
    quat = np.array(quat, dtype=np.float64)
    quat[3] = min(max(quat[3], -1.0), 1.0)
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * np.arccos(quat[3])) / den


def proprio(obs):
    """OFT's 8-D LIBERO proprio: eef position, eef axis-angle, the two gripper joints."""
    return np.concatenate([obs["robot0_eef_pos"], quat2axisangle(obs["robot0_eef_quat"]),
                           obs["robot0_gripper_qpos"]])


def sample_start(sampler):
    """A fresh start state: a hard reset rebuilds the scene and samples new placements (a soft
    reset misplaces objects that sit on fixtures). `sampler` is a `make_env(...,
    resolution=None, hard_reset=True)` env. Returns (state vector, fixture poses)."""
    sampler.reset()
    return sampler.get_sim_state().copy(), fixture_poses(sampler)


def parse_range(text, limit):
    """'A-B' (inclusive) or 'A' -> list of ints, checked against `limit`."""
    if text is None:
        return list(range(limit))
    a, _, b = text.partition("-")
    lo, hi = int(a), int(b or a)
    if not 0 <= lo <= hi < limit:
        raise SystemExit(f"range {text!r} is outside 0-{limit - 1}")
    return list(range(lo, hi + 1))


def parse_list(text, limit):
    """'0,3,5' or '0-4' -> list of ints."""
    if text is None:
        return list(range(limit))
    out = []
    for part in text.split(","):
        out.extend(parse_range(part.strip(), limit))
    return sorted(set(out))
