"""Cheetah and hopper: success rules on synthetic traces (eq. 4.14, 4.15) and metrics in info."""

import numpy as np
import pytest

import gsf_ppo_cheetah as cheetah
import gsf_ppo_hopper as hopper
from common.envs import DMCEnv


# --- cheetah: speed >= 3 m/s for >= 100 consecutive control steps (eq. 4.14) -------------------
def test_cheetah_success_on_speed_traces():
    args = cheetah.Args()
    assert not cheetah.episode_success({"speed": np.zeros(1000)}, args)
    assert cheetah.episode_success({"speed": np.full(1000, 3.5)}, args)
    ramp = np.concatenate([np.linspace(0, 3, 500), np.full(100, 3.0), np.zeros(400)])
    assert cheetah.episode_success({"speed": ramp}, args)  # 3.0 counts (>=), exactly 100 steps
    burst = np.tile(np.concatenate([np.full(99, 5.0), [2.9]]), 10)  # fast, but never 100 in a row
    assert not cheetah.episode_success({"speed": burst}, args)
    assert not cheetah.episode_success({"speed": np.full(1000, 3.5)}, cheetah.Args(success_speed=4.0))
    assert cheetah.episode_success({"speed": burst}, cheetah.Args(success_steps=99))


# --- hopper: >= 5 m forward and height >= 0.3 at every one of the last 500 steps (eq. 4.15) ----
def hop_trace(distance, heights):
    return {"x": np.linspace(0, distance, len(heights)), "height": np.asarray(heights, float)}


def test_hopper_success_needs_distance_and_staying_up():
    args = hopper.Args()
    assert hopper.episode_success(hop_trace(6.0, np.full(1000, 0.5)), args)
    assert not hopper.episode_success(hop_trace(4.9, np.full(1000, 0.5)), args)  # too short
    assert hopper.episode_success(hop_trace(5.0, np.full(1000, 0.3)), args)  # both bounds inclusive


def test_hopper_run_that_travels_far_but_falls_does_not_count():
    args = hopper.Args()
    heights = np.full(1000, 0.6)
    heights[900:] = 0.1  # fell near the end, after travelling 12 m
    assert not hopper.episode_success(hop_trace(12.0, heights), args)
    one_dip = np.full(1000, 0.6)
    one_dip[700] = 0.29  # a single control step below the height inside the last 500
    assert not hopper.episode_success(hop_trace(8.0, one_dip), args)


def test_hopper_early_fall_outside_the_window_is_forgiven():
    heights = np.full(1000, 0.6)
    heights[100:200] = 0.1  # fell early, got up, hopped on
    assert hopper.episode_success(hop_trace(7.0, heights), hopper.Args())
    assert not hopper.episode_success(hop_trace(7.0, heights), hopper.Args(success_steps=900))


def test_hopper_backwards_does_not_count():
    assert not hopper.episode_success(hop_trace(-6.0, np.full(1000, 0.5)), hopper.Args())


# --- metrics arrive in info, one value per control step ------------------------------------------
@pytest.mark.parametrize("module,domain,task,keys", [
    (cheetah, "cheetah", "run", {"speed"}),
    (hopper, "hopper", "hop", {"x", "height", "speed"}),
])
def test_task_metrics_in_info(module, domain, task, keys):
    env = DMCEnv(domain, task, obs_type="state", action_repeat=2, metrics_fn=module.task_metrics)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.ones(env.action_space.shape, np.float32))
    assert {k[len("metrics/"):] for k in info} == keys
    for key in keys:
        assert info[f"metrics/{key}"].shape == (2,) and np.all(np.isfinite(info[f"metrics/{key}"]))
    assert info["metrics/speed"][-1] == pytest.approx(float(env.physics.speed()))
    targets = module.probe_targets({k: v[None] for k, v in ((k[len("metrics/"):], v) for k, v in info.items())})
    assert targets.shape[0] == 1 and np.all(np.isfinite(targets))
