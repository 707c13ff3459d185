"""DeepMind Control Suite tasks as gymnasium environments, plus vector-env construction.

`DMCEnv` turns one dm_control task into a `gymnasium.Env`:
  * Box action space in the task's bounds; Box observation space, uint8 channels-first frames
    (`obs_type="pixels"`), the flattened float32 proprioceptive vector (`obs_type="state"`), or that
    vector without its velocities (`obs_type="position"`: what one frame shows, for diagnosis);
  * `reset(seed=...)` reseeds the task's RNG, so the same seed gives the same first observation;
  * action repeat: one decision is applied for `action_repeat` control steps, rewards are summed;
  * DMC episodes never terminate, they are cut at 1000 control steps: `terminated` is always
    False and `truncated` is True on the decision that reaches the limit;
  * a per-task `metrics_fn(physics) -> dict[str, float]` is evaluated after every control step
    inside the env process (vector envs hide the physics from the learner); the values arrive
    in `info` as arrays of length `action_repeat`, one entry per control step.
"""

from __future__ import annotations

import os
from typing import Callable

import gymnasium as gym
import numpy as np

# Headless software rendering by default; a user's own MUJOCO_GL (osmesa, glfw) wins.
os.environ.setdefault("MUJOCO_GL", "egl")

MetricsFn = Callable[[object], dict]

# Episodes of every DMC task we use are 1000 control steps long.
DMC_EPISODE_STEPS = 1000


class GLBackendError(RuntimeError):
    """Raised when no OpenGL backend can render frames for pixel observations."""


def check_gl_backend() -> None:
    """Render one tiny frame in a child process; raise GLBackendError if it cannot.

    A child process keeps the learner free of GL state, so vector-env workers start clean.
    """
    import subprocess
    import sys

    code = (
        "from dm_control import suite\n"
        "e = suite.load('cartpole', 'swingup')\n"
        "e.physics.render(8, 8, camera_id=0)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=os.environ.copy())
    if result.returncode != 0:
        last = (result.stderr.strip().splitlines() or ["unknown error"])[-1]
        raise GLBackendError(
            f"no working OpenGL backend for pixel observations (MUJOCO_GL={os.environ['MUJOCO_GL']}: {last}); "
            "install Mesa EGL or OSMesa (apt install libegl1 libgl1-mesa-dri / libosmesa6) or use --obs-type state"
        )


class DMCEnv(gym.Env):
    """One dm_control task as a gymnasium env (see module docstring)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        domain: str,
        task: str,
        obs_type: str = "pixels",
        action_repeat: int = 2,
        image_size: int = 64,
        camera_id: int = 0,
        render_quality: str = "fast",
        edges: bool = False,
        metrics_fn: MetricsFn | None = None,
    ):
        if obs_type not in ("pixels", "state", "position"):
            raise ValueError(f"obs_type must be 'pixels', 'state' or 'position', got {obs_type!r}")
        if render_quality not in ("fast", "full"):
            raise ValueError(f"render_quality must be 'fast' or 'full', got {render_quality!r}")
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        from dm_control import suite

        self._env = suite.load(domain, task, task_kwargs={"random": 0})
        self.physics = self._env.physics
        self.obs_type, self.action_repeat, self.edges = obs_type, action_repeat, edges
        self.image_size, self.camera_id, self.render_quality = image_size, camera_id, render_quality
        self.metrics_fn = metrics_fn
        self._camera = None
        self._control_steps = 0

        spec = self._env.action_spec()
        self.action_space = gym.spaces.Box(spec.minimum.astype(np.float32), spec.maximum.astype(np.float32))
        if obs_type == "pixels":
            channels = 4 if edges else 3
            self.observation_space = gym.spaces.Box(0, 255, (channels, image_size, image_size), np.uint8)
        else:
            dim = sum(int(np.prod(v.shape)) for k, v in self._env.observation_spec().items() if self._keeps(k))
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)

    # --- observations -------------------------------------------------------------------------
    def _make_camera(self):
        from dm_control.mujoco.engine import Camera
        from dm_control.mujoco.wrapper.mjbindings import enums

        if self.render_quality == "fast":
            # Multisampling is fixed when the offscreen buffer is created, so set it first.
            self.physics.model.vis.quality.offsamples = 0
        # One persistent camera: physics.render() would build a new one for every frame.
        camera = Camera(self.physics, self.image_size, self.image_size, camera_id=self.camera_id)
        if self.render_quality == "fast":
            # Shadows and reflections cost most of the software render time (~15x, README).
            camera.scene.flags[enums.mjtRndFlag.mjRND_SHADOW] = 0
            camera.scene.flags[enums.mjtRndFlag.mjRND_REFLECTION] = 0
        return camera

    def render(self) -> np.ndarray:
        """The current camera frame, HxWx3 uint8."""
        if self._camera is None:
            self._camera = self._make_camera()
        return self._camera.render()

    def _observation(self, time_step) -> np.ndarray:
        if self.obs_type != "pixels":
            return np.concatenate([np.asarray(v, np.float32).ravel() for k, v in time_step.observation.items()
                                   if self._keeps(k)])
        frame = self.render()
        channels = [frame]
        if self.edges:
            import cv2

            # Thesis 4.1.1 "feature extraction": an edge map as a fourth channel.
            channels.append(cv2.Canny(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), 50, 150)[..., None])
        return np.ascontiguousarray(np.concatenate(channels, axis=-1).transpose(2, 0, 1))

    def _keeps(self, key: str) -> bool:
        """Which entries of DMC's observation dict the vector holds: all, or all but velocities."""
        return self.obs_type == "state" or key != "velocity"

    def _metrics(self) -> dict:
        return {} if self.metrics_fn is None else self.metrics_fn(self.physics)

    # --- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            # dm_control draws initial states from task.random; reseed it for reproducible resets.
            self._env.task._random = np.random.RandomState(seed)
        time_step = self._env.reset()
        self._control_steps = 0
        info = {f"metrics/{k}": np.full(self.action_repeat, v, np.float64) for k, v in self._metrics().items()}
        return self._observation(time_step), info

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        reward = 0.0
        metrics = {}
        for i in range(self.action_repeat):
            time_step = self._env.step(action)
            self._control_steps += 1
            reward += time_step.reward or 0.0
            for k, v in self._metrics().items():
                metrics.setdefault(k, np.full(self.action_repeat, np.nan, np.float64))[i] = v
            if time_step.last():
                break
        truncated = time_step.last() or self._control_steps >= DMC_EPISODE_STEPS
        info = {f"metrics/{k}": v for k, v in metrics.items()}
        return self._observation(time_step), float(reward), False, bool(truncated), info

    # --- exact resume -------------------------------------------------------------------------
    @property
    def snapshot(self) -> dict:
        """Everything needed to continue this episode bit-for-bit: physics, task RNG, step count."""
        return {
            "physics": self.physics.get_state().copy(),
            "task_random": self._env.task.random.get_state(),
            "control_steps": self._control_steps,
            "dm_step_count": self._env._step_count,
            "reset_next_step": self._env._reset_next_step,
        }

    @snapshot.setter
    def snapshot(self, snapshot: dict) -> None:
        with self.physics.reset_context():
            self.physics.set_state(snapshot["physics"])
        self._env.task.random.set_state(snapshot["task_random"])
        self._control_steps = snapshot["control_steps"]
        self._env._step_count = snapshot["dm_step_count"]
        self._env._reset_next_step = snapshot["reset_next_step"]

    def close(self):
        if self._camera is not None:
            self._camera._scene.free()  # release the scene; the GL context goes with the physics
            self._camera = None


def make_env(domain: str, task: str, metrics_fn: MetricsFn | None = None, **kwargs) -> Callable[[], gym.Env]:
    """A thunk for vector envs. ClipAction keeps PPO's Gaussian samples inside the task's bounds."""

    def thunk():
        return gym.wrappers.ClipAction(DMCEnv(domain, task, metrics_fn=metrics_fn, **kwargs))

    return thunk


def make_vector_env(
    domain: str, task: str, num_envs: int, kind: str = "async", metrics_fn: MetricsFn | None = None, **kwargs
) -> gym.vector.VectorEnv:
    """`num_envs` copies of a task in gymnasium's sync or async vector env.

    Autoreset is SAME_STEP: when an episode ends, the returned observation is already the next
    episode's first one and the last one sits in info["final_obs"]; the learner needs that last
    observation to bootstrap the value of a time-limit cut.
    """
    if kind not in ("sync", "async"):
        raise ValueError(f"vector env kind must be 'sync' or 'async', got {kind!r}")
    fns = [make_env(domain, task, metrics_fn, **kwargs) for _ in range(num_envs)]
    mode = gym.vector.AutoresetMode.SAME_STEP
    if kind == "sync":
        envs = gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
    else:
        # spawn: workers start without the learner's torch threads or GL state.
        envs = gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode, context="spawn")
    return gym.wrappers.vector.RecordEpisodeStatistics(envs)


def env_snapshots(envs: gym.vector.VectorEnv) -> list:
    """Per-env snapshots (physics, task RNG, counters) for exact resume."""
    return list(envs.unwrapped.get_attr("snapshot"))


def restore_env_snapshots(envs: gym.vector.VectorEnv, snapshots: list) -> None:
    envs.unwrapped.set_attr("snapshot", list(snapshots))
