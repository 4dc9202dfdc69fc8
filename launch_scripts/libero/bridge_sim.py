"""The LIBERO side of the bridge: suites, tasks and start states (checked before anything
starts), the headless environment with OpenVLA's LIBERO evaluation conventions
(openvla experiments/robot/libero/run_libero_eval.py and OpenVLA-OFT's), what the camera
publishes and how a policy action becomes the env's action.

Conventions kept exactly:
- render 256x256 (`env_img_res`), both cameras rotated 180 degrees (`img[::-1, ::-1]`);
- 10 wait steps of [0, 0, 0, 0, 0, 0, -1] before the first query, `done` not checked there;
- max steps per suite (spatial 220, object 280, goal 300, libero_10 520, libero_90 400), the
  loop running while t < max_steps + 10;
- the gripper: the policy's [0, 1] (0 close, 1 open) -> [-1, 1] -> sign -> inverted, the env's
  -1 open / +1 close;
- OFT's 8-D proprio: eef position, eef axis-angle, the two gripper joint positions;
- one env per task, `env.seed(0)` once, then one reset per episode in order: episode i sees
  the fixtures (cabinet, stove: re-placed at every reset from NumPy's global generator) that
  OpenVLA's i-th hard reset gives. Resets here are soft (0.1 s instead of 3-7 s); the
  generator's state before each reset is recorded first, so any episode, in any order, gets
  the i-th draw (a soft reset after seed(0) draws what a hard one does: checked).
  After each reset the gripper's remembered action is zeroed (a soft reset keeps it).
"""

import contextlib
import hashlib
import importlib.util
import io
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

import envs

WAIT_STEPS = 10
WAIT_ACTION = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
RESOLUTION = 256
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
ALIASES = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal", "10": "libero_10",
           "long": "libero_10", "90": "libero_90"}
SEED = 0


class BadInput(Exception):
    """A suite, task, start state or file the run cannot use (exit 2)."""


class Unavailable(Exception):
    """LIBERO or headless rendering is missing (exit 4)."""


def import_libero():
    """The LIBERO modules, or Unavailable with what to install. Headless rendering is
    checked first: robosuite opens its GL platform on import."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    check_rendering()
    try:
        # robosuite warns on import that it has no private macro file: not ours to say.
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            from libero.libero import benchmark, get_libero_path
            from libero.libero.envs import OffScreenRenderEnv
    except ImportError as e:
        raise Unavailable(f"LIBERO is not installed in {sys.prefix} ({e}): run . launch_scripts/libero/bridge_venv.sh") from e
    except Exception as e:  # noqa: BLE001: robosuite's GL context at import
        raise Unavailable(f"LIBERO cannot start its renderer (MUJOCO_GL={os.environ['MUJOCO_GL']}): "
                          f"{type(e).__name__}: {e}") from e
    import logging
    import warnings

    # libero.envs.venv sets DeprecationWarnings to "once"; bddl's lark then warns at the
    # first env: noise on stderr, where errors go.
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    for handler in logging.getLogger("robosuite").handlers:
        if isinstance(handler, logging.StreamHandler) and isinstance(handler.stream, io.StringIO):
            handler.setStream(sys.stderr)
    return benchmark, get_libero_path, OffScreenRenderEnv


_rendering_ok = False


def check_rendering():
    """One offscreen GL context, as the env makes it (MUJOCO_GL, EGL by default)."""
    global _rendering_ok
    if _rendering_ok:
        return
    backend = os.environ.get("MUJOCO_GL", "egl")
    hint = "install Mesa's EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)" if backend == "egl" \
        else f"check MUJOCO_GL={backend}"
    if importlib.util.find_spec("mujoco") is None:
        raise Unavailable(f"LIBERO is not installed in {sys.prefix} (no mujoco): run . launch_scripts/libero/bridge_venv.sh")
    hook = sys.unraisablehook
    sys.unraisablehook = lambda *_: None  # a half-made context's __del__ complains at exit
    error = None
    try:
        import mujoco  # opens the GL platform MUJOCO_GL names

        ctx = mujoco.GLContext(64, 64)
        ctx.make_current()
        ctx.free()
    except Exception as e:  # noqa: BLE001: any failure means no headless rendering
        error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    # Raised out here, once the half-made context is collected (the exception's traceback
    # would keep it alive until exit).
    import gc

    gc.collect()
    sys.unraisablehook = hook
    if error:
        raise Unavailable(f"headless rendering (MUJOCO_GL={backend}) is not available: {error}; {hint}")
    _rendering_ok = True


def suite_name(name):
    name = ALIASES.get(name, name)
    if name not in MAX_STEPS:
        raise BadInput(f"no LIBERO suite {name!r} (suites: {', '.join(MAX_STEPS)})")
    return name


def parse_indices(text, count, what, owner):
    """'0,3,5-9' -> [0, 3, 5, 6, 7, 8, 9], each in [0, count)."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise BadInput(f"bad {what} list {text!r} (expected e.g. 0,3,5-9)") from None
    bad = [i for i in out if not 0 <= i < count]
    if bad:
        raise BadInput(f"{owner} has {count} {what}s (0-{count - 1}): no {what} {bad[0]}")
    if not out:
        raise BadInput(f"empty {what} list {text!r}")
    return list(dict.fromkeys(out))


@dataclass
class TaskSpec:
    suite: str
    index: int
    name: str
    language: str
    bddl: str
    init_states: np.ndarray  # (N, D), the suite's or the file's
    init_source: str  # "suite" or "file:<name>:<sha256[:12]>"


class Suite:
    """A suite's tasks and start states (no env made)."""

    def __init__(self, name):
        benchmark, get_libero_path, _ = import_libero()
        self.name = suite_name(name)
        with contextlib.redirect_stdout(io.StringIO()):
            self.bench = benchmark.get_benchmark_dict()[self.name]()
        self.bddl_root = get_libero_path("bddl_files")
        self.max_steps = MAX_STEPS[self.name]
        self.n_tasks = self.bench.get_num_tasks()

    def task(self, i, init_file=None):
        t = self.bench.get_task(i)
        with contextlib.redirect_stdout(io.StringIO()):
            states = np.asarray(self.bench.get_task_init_states(i))
        source = "suite"
        if init_file is not None:
            states, source = load_init_file(init_file, states.shape[1], f"{self.name} task {i}")
        return TaskSpec(self.name, i, t.name, t.language, os.path.join(self.bddl_root, t.problem_folder, t.bddl_file),
                        states, source)


def load_init_file(path, dim, what):
    try:
        states = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise BadInput(f"cannot read init file {path}: {e}") from None
    if states.ndim != 2 or states.shape[1] != dim or states.shape[0] == 0 or states.dtype.kind != "f":
        raise BadInput(f"init file {path} holds {states.dtype} {states.shape}; {what} needs float (N, {dim}) start states "
                       "(as get_task_init_states returns them)")
    if not np.isfinite(states).all():
        raise BadInput(f"init file {path} holds non-finite values")
    digest = hashlib.sha256(np.ascontiguousarray(states).tobytes()).hexdigest()[:12]
    return states, f"file:{os.path.basename(path)}:{digest}"


def env_action(policy_action):
    """The node's un-normalized action (gripper 0 close .. 1 open) as the env takes it
    (OpenVLA: normalize_gripper_action(binarize=True), then invert_gripper_action)."""
    a = np.array(policy_action, dtype=np.float64)[:7]
    a[6] = -np.sign(2.0 * a[6] - 1.0)
    return a


class TimedRender:
    """Wraps the sim's render to split an env step into rendering and the rest (physics,
    controller, observables)."""

    def __init__(self, sim):
        self.seconds = 0.0
        self.inner = sim.render

        def render(*args, **kwargs):
            t = time.perf_counter()
            try:
                return self.inner(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t

        sim.render = render


class LiberoEnv:
    """One task's env, reset to a start state per episode."""

    def __init__(self, spec, wrist, max_resets):
        _, _, OffScreenRenderEnv = import_libero()
        self.spec = spec
        self.wrist = wrist
        cameras = ["agentview", "robot0_eye_in_hand"] if wrist else ["agentview"]
        t = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            self.env = OffScreenRenderEnv(bddl_file_name=spec.bddl, camera_heights=RESOLUTION, camera_widths=RESOLUTION,
                                          camera_names=cameras, hard_reset=False)
        self.env.seed(SEED)
        # The generator's state before reset k, k = 0..max_resets-1: episode k's fixtures.
        self.rng_states = []
        for _ in range(max_resets):
            self.rng_states.append(np.random.get_state())
            self.env.reset()
        self.make_s = time.perf_counter() - t
        self.render = TimedRender(self.env.env.sim)

    def start(self, k):
        """Reset for the episode on start state k; returns its first observation."""
        np.random.set_state(self.rng_states[k])
        self.env.reset()
        obs = self.env.set_init_state(self.spec.init_states[k])
        gripper = self.env.robots[0].gripper
        gripper.current_action = np.zeros_like(gripper.current_action)
        return obs

    @property
    def sim_time(self):
        return float(self.env.env.sim.data.time)

    def step(self, action):
        obs, _reward, done, _info = self.env.step(list(map(float, action)))
        return obs, bool(done)

    @staticmethod
    def agentview(obs):
        return np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])

    @staticmethod
    def wrist_image(obs):
        return np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1])

    @staticmethod
    def proprio(obs):
        return envs.proprio(obs)

    def close(self):
        with contextlib.suppress(Exception):
            self.env.close()
