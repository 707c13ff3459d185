"""The env builder: spaces, seeding, action repeat, truncation, metrics in info, snapshots."""

import numpy as np
import pytest
from dm_control import suite

from common.envs import DMC_EPISODE_STEPS, DMCEnv, env_snapshots, make_vector_env, restore_env_snapshots
from gsf_ppo_cartpole import task_metrics


@pytest.mark.parametrize("obs_type,shape,dtype", [("pixels", (3, 64, 64), np.uint8), ("state", (5,), np.float32)])
def test_spaces_and_dtypes(obs_type, shape, dtype):
    env = DMCEnv("cartpole", "swingup", obs_type=obs_type)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.shape == shape and env.observation_space.dtype == dtype
    assert obs.shape == shape and obs.dtype == dtype
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (1,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)


@pytest.mark.parametrize("domain,task", [("cartpole", "swingup"), ("cheetah", "run"), ("hopper", "hop")])
def test_position_is_the_state_without_its_velocities(domain, task):
    state, position = DMCEnv(domain, task, obs_type="state"), DMCEnv(domain, task, obs_type="position")
    obs_state, _ = state.reset(seed=5)
    obs_position, _ = position.reset(seed=5)
    raw = suite.load(domain, task, task_kwargs={"random": 5}).reset().observation
    without_velocity = np.concatenate([np.ravel(v) for k, v in raw.items() if k != "velocity"]).astype(np.float32)
    np.testing.assert_array_equal(obs_position, without_velocity)
    assert position.observation_space.shape == obs_position.shape
    assert len(obs_state) == len(obs_position) + raw["velocity"].size


@pytest.mark.parametrize("domain,task", [("cartpole", "swingup"), ("cheetah", "run"), ("hopper", "hop")])
def test_each_domain_renders_a_frame_that_moves(domain, task):
    """The pixel path is run end to end on cartpole alone (tests/test_smoke.py); each domain's own camera here."""
    env = DMCEnv(domain, task, obs_type="pixels")
    first, _ = env.reset(seed=0)
    for _ in range(20):
        later, *_ = env.step(np.full(env.action_space.shape, 0.5, dtype=np.float32))
    assert first.shape == later.shape == (3, 64, 64) and first.dtype == np.uint8
    assert first.std() > 10, f"{domain}'s frame looks blank (pixel std {first.std():.1f})"
    assert np.abs(first.astype(float) - later).mean() > 1, f"{domain} did not move in 20 decisions"


def test_edges_channel():
    env = DMCEnv("cartpole", "swingup", obs_type="pixels", edges=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4, 64, 64)
    assert set(np.unique(obs[3])) <= {0, 255} and obs[3].any()


@pytest.mark.parametrize("obs_type", ["pixels", "state"])
def test_same_seed_same_first_observation(obs_type):
    a, b = DMCEnv("cartpole", "swingup", obs_type=obs_type), DMCEnv("cartpole", "swingup", obs_type=obs_type)
    obs_a, _ = a.reset(seed=7)
    obs_b, _ = b.reset(seed=7)
    obs_c, _ = b.reset(seed=8)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert not np.array_equal(obs_a, obs_c)


def test_action_repeat_sums_dmc_rewards():
    env = DMCEnv("cartpole", "swingup", obs_type="state", action_repeat=3)
    env.reset(seed=3)
    raw = suite.load("cartpole", "swingup", task_kwargs={"random": 3})
    raw.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        action = rng.uniform(-1, 1, size=1).astype(np.float32)
        _, reward, _, _, _ = env.step(action)
        expected = sum(raw.step(action).reward for _ in range(3))
        assert reward == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert env.physics.data.time == pytest.approx(raw.physics.data.time)


def test_truncation_at_1000_env_steps():
    env = DMCEnv("cartpole", "swingup", obs_type="state", action_repeat=2)
    env.reset(seed=0)
    decisions = 0
    while True:
        _, _, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
        decisions += 1
        assert not terminated, "DMC episodes are cut, never terminated"
        if truncated:
            break
        assert decisions < DMC_EPISODE_STEPS
    assert decisions * 2 == DMC_EPISODE_STEPS


def test_task_metrics_in_info_per_control_step():
    env = DMCEnv("cartpole", "swingup", obs_type="state", action_repeat=2, metrics_fn=task_metrics)
    _, info = env.reset(seed=0)
    # Swing-up starts hanging: |angle| near pi.
    assert np.all(np.abs(info["metrics/pole_angle"]) > 3.0)
    _, _, _, _, info = env.step(np.ones(1, np.float32))
    angles = info["metrics/pole_angle"]
    assert angles.shape == (2,) and np.all(np.isfinite(angles))
    qpos_angle = float(env.physics.named.data.qpos["hinge_1"][0])
    assert angles[-1] == pytest.approx(np.arctan2(np.sin(qpos_angle), np.cos(qpos_angle)))


def test_fast_render_is_close_to_full_render():
    fast = DMCEnv("cartpole", "swingup", render_quality="fast")
    full = DMCEnv("cartpole", "swingup", render_quality="full")
    a, _ = fast.reset(seed=0)
    b, _ = full.reset(seed=0)
    diff = np.abs(a.astype(float) - b.astype(float)).mean()
    assert 0 < diff < 10, diff


@pytest.mark.parametrize("kind", ["sync", "async"])
def test_vector_env_snapshot_restores_episode_exactly(kind):
    envs = make_vector_env("cartpole", "swingup", 2, kind, task_metrics, obs_type="state")
    try:
        envs.reset(seed=1)
        actions = np.full((2, 1), 0.3, np.float32)
        for _ in range(5):
            envs.step(actions)
        snapshots = env_snapshots(envs)
        first = [envs.step(actions)[0] for _ in range(3)]
        restore_env_snapshots(envs, snapshots)
        second = [envs.step(actions)[0] for _ in range(3)]
        for x, y in zip(first, second):
            np.testing.assert_array_equal(x, y)
    finally:
        envs.close()


def test_vector_env_same_step_autoreset_gives_final_obs():
    envs = make_vector_env("cartpole", "swingup", 2, "sync", task_metrics, obs_type="state")
    envs.reset(seed=0)
    for step in range(DMC_EPISODE_STEPS // 2):
        obs, _, _, truncated, info = envs.step(np.zeros((2, 1), np.float32))
    assert truncated.all()
    assert "final_obs" in info and info["final_obs"][0].shape == (5,)
    assert "metrics/pole_angle" in info["final_info"]
    np.testing.assert_array_equal(info["episode"]["l"], [500, 500])
    envs.close()
