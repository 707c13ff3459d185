"""Short real runs of the script: logging keys, checkpoint + resume, determinism, bad input."""

import glob
import json
import os
import subprocess
import sys

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["gsf_ppo_cartpole.py", "gsf_ppo_cheetah.py", "gsf_ppo_hopper.py"]

# Small but complete: random phase, VAE warm-up, goal refreshes, PPO iterations, 2 evals, checkpoints.
SMALL = [
    "--total-timesteps", "4000", "--random-steps", "1000", "--vae-warmup-updates", "10", "--num-envs", "2",
    "--num-steps", "64", "--num-minibatches", "4", "--update-epochs", "2", "--eval-every", "2000",
    "--eval-episodes", "1", "--goal-refresh-every", "1000", "--checkpoint-every", "1000", "--num-goals", "8",
    "--kmeans-sample", "256", "--vae-updates-per-rollout", "2", "--competence-window", "2",
    # one torch thread: the env workers need the other core (measured: 2 threads here thrash)
    "--torch-threads", "1",
    # the eval steps and frame counts asserted below are those of action repeat 2 (cartpole's default is 8)
    "--action-repeat", "2",
]

CLEANRL_KEYS = ["charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/learning_rate",
                "losses/value_loss", "losses/policy_loss", "losses/entropy", "losses/approx_kl", "losses/clipfrac",
                "losses/explained_variance"]
OUR_KEYS = ["eval/episodic_return", "eval/success_rate", "vae/recon_loss", "vae/kl", "intrinsic/novelty",
            "intrinsic/learning_progress", "intrinsic/goal_term", "reward/extrinsic", "reward/total",
            "goals/competence_mean", "goals/lp_mean", "goals/reach_rate", "goals/task_goal"]


def run_script(tmp_path, *extra, check=True, script="gsf_ppo_cartpole.py"):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    cmd = [sys.executable, os.path.join(ROOT, script), "--run-dir", str(tmp_path), *SMALL, *extra]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    if check and result.returncode != 0:
        raise AssertionError(f"exit {result.returncode}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    return result


def only_run_dir(tmp_path):
    (run_dir,) = glob.glob(os.path.join(str(tmp_path), "*__gsf_ppo_*"))
    return run_dir


def scalars(run_dir):
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


def eval_returns(run_dir):
    return [e["returns"] for e in json.load(open(os.path.join(run_dir, "eval_history.json")))["evals"]]


def check_smoke_run(run_dir, result, obs_type):
    """The logging keys, the pictures of every goal refresh, the two evals, the checkpoint, the progress line."""
    acc = scalars(run_dir)
    tags = set(acc.Tags()["scalars"])
    missing = [k for k in CLEANRL_KEYS + OUR_KEYS if k not in tags]
    assert not missing, f"missing TensorBoard keys: {missing}"
    assert "hyperparameters/text_summary" in acc.Tags()["tensors"]
    pictures = ["latent_map"] + (["reconstructions", "decoded_centroids"] if obs_type == "pixels" else [])
    assert {"goals/latent_map"} <= set(acc.Tags()["images"])
    if obs_type == "pixels":
        assert {"vae/reconstructions", "goals/decoded_centroids"} <= set(acc.Tags()["images"])
    check_pictures(os.path.join(run_dir, "images"), pictures, refreshes=4)
    evals = json.load(open(os.path.join(run_dir, "eval_history.json")))["evals"]
    assert [e["step"] for e in evals] == [3048, 4072]
    for e in evals:
        assert 0 <= e["episodic_return"] <= 1000 and 0 <= e["success_rate"] <= 1
    assert os.path.isfile(os.path.join(run_dir, "last.ckpt"))
    assert "steps/s" in result.stdout and "ETA" in result.stdout


@pytest.mark.parametrize("script", SCRIPTS)
def test_state_smoke_run_writes_the_logging_keys(tmp_path, script):
    result = run_script(tmp_path, "--obs-type", "state", "--vector-env", "async", script=script)
    check_smoke_run(only_run_dir(tmp_path), result, "state")


def test_same_seed_gives_identical_eval_returns(tmp_path):
    """Async env workers and all. One script stands for the three: the seeding is in the shared sections,
    and tests/test_regress.py reruns each script's recorded seed (to the last bit on the recorded platform)."""
    for name in ("a", "b"):
        run_script(tmp_path / name, "--obs-type", "state", "--vector-env", "async", "--seed", "3")
    first, second = eval_returns(only_run_dir(tmp_path / "a")), eval_returns(only_run_dir(tmp_path / "b"))
    assert first == second
    assert len(first) == 2


def test_pixel_smoke_run_writes_the_logging_keys_pictures_and_an_eval_video(tmp_path):
    """Cartpole end to end from pixels, then --eval-only on its checkpoint writes the video. One script
    stands for the three: the pixel path (VAE, pictures, video) is in the shared sections, which
    tests/test_shared_sections.py holds identical, and each domain's camera is rendered in tests/test_envs.py."""
    import cv2

    # --vae-lr 1e-3: the few updates of this budget at cartpole's default 1e-4 leave the decoder's output flat
    result = run_script(tmp_path, "--obs-type", "pixels", "--vector-env", "sync", "--vae-lr", "1e-3")
    run_dir = only_run_dir(tmp_path)
    check_smoke_run(run_dir, result, "pixels")

    run_script(tmp_path, "--obs-type", "pixels", "--vector-env", "sync", "--eval-only", "--capture-video",
               "--resume", os.path.join(run_dir, "last.ckpt"))
    (video,) = glob.glob(os.path.join(run_dir, "videos", "*.mp4"))
    capture = cv2.VideoCapture(video)
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == 500, "one eval episode: 1000 control steps at action repeat 2"
    # A title strip over three 256x256 panels: frame | reconstruction | decoded goal.
    assert frames[0].shape[1] == 3 * 256 and frames[0].shape[0] >= 256
    panels = frames[len(frames) // 2][-256:].reshape(256, 3, 256, 3).transpose(1, 0, 2, 3)
    assert all(panel.std() > 5 for panel in panels), [float(panel.std()) for panel in panels]
    check_pictures(os.path.join(run_dir, "eval_only", "images"), ["reconstructions", "decoded_centroids", "latent_map"],
                   refreshes=1)


# Smallest size of each picture (height, width) with SMALL's 8 goals and 8 reconstructed frames.
PICTURE_MIN_SHAPE = {"reconstructions": (250, 1000), "decoded_centroids": (400, 380), "latent_map": (370, 360)}


def check_pictures(image_dir, names, refreshes):
    """One PNG per goal refresh and picture, of the expected size and not blank."""
    import cv2

    for name in names:
        paths = sorted(glob.glob(os.path.join(image_dir, f"{name}_*.png")))
        assert len(paths) == refreshes, (name, paths)
        image = cv2.imread(paths[-1])
        min_h, min_w = PICTURE_MIN_SHAPE[name]
        assert image.shape[0] >= min_h and image.shape[1] >= min_w and image.shape[2] == 3, (name, image.shape)
        assert image.std() > 10, f"{name} looks blank (pixel std {image.std():.1f})"


def test_checkpoint_loads_and_resumes(tmp_path):
    run_script(tmp_path, "--obs-type", "state", "--vector-env", "sync")
    run_dir = only_run_dir(tmp_path)
    first_steps = [e.step for e in scalars(run_dir).Scalars("charts/SPS")]
    result = run_script(tmp_path, "--obs-type", "state", "--vector-env", "sync", "--total-timesteps", "6000",
                        "--resume", os.path.join(run_dir, "last.ckpt"))
    assert "resumed from" in result.stdout and "at env step 4,0" in result.stdout
    assert only_run_dir(tmp_path) == run_dir, "a resumed run keeps its folder"
    steps = [e.step for e in scalars(run_dir).Scalars("charts/SPS")]
    assert steps[: len(first_steps)] == first_steps
    assert max(steps) >= 6000 and len(steps) == len(set(steps)), "resumed run continues the step axis once"
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["global_step"] >= 6000

    # --eval-only: load the checkpoint, evaluate once, write the video, train nothing.
    ckpt = os.path.join(run_dir, "last.ckpt")
    before = os.path.getmtime(ckpt)
    result = run_script(tmp_path, "--obs-type", "state", "--vector-env", "sync", "--eval-only", "--capture-video",
                        "--resume", ckpt)
    evaluation = json.loads(result.stdout.strip().splitlines()[-1])
    assert evaluation["step"] == summary["global_step"] and len(evaluation["returns"]) == 1
    videos = glob.glob(os.path.join(run_dir, "videos", "*.mp4"))
    assert videos and os.path.getsize(videos[0]) > 10_000
    check_pictures(os.path.join(run_dir, "eval_only", "images"), ["latent_map"], refreshes=1)
    assert os.path.getmtime(ckpt) == before, "eval-only must not touch the checkpoint"


BAD_INPUT = [
    (["--obs-type", "rgb"], "--obs-type must be 'pixels', 'state' or 'position'"),
    (["--num-envs", "0"], "--num-envs must be > 0"),
    (["--vae-batch-size", "-3"], "--vae-batch-size must be > 0"),
    (["--num-goals", "5000"], "--num-goals 5000 is larger than"),
    (["--num-minibatches", "5"], "does not divide into --num-minibatches 5"),
    (["--resume", "/nonexistent/x.ckpt"], "no such file"),
    (["--eval-only"], "--eval-only needs --resume"),
    (["--gamma", "1.5"], "--gamma must be in (0, 1]"),
    (["--beta", "-1"], "--beta must be >= 0"),
]


@pytest.mark.parametrize("flags,message", BAD_INPUT)
def test_bad_input_fails_at_start_with_one_line(tmp_path, capsys, flags, message):
    """Through the script's main() in this process (a process per case would pay torch's import each time;
    the command line's own path is the next test)."""
    import tyro

    import gsf_ppo_cartpole

    args = tyro.cli(gsf_ppo_cartpole.Args, args=["--run-dir", str(tmp_path), *SMALL, "--obs-type", "state", *flags])
    with pytest.raises(SystemExit) as exited:
        gsf_ppo_cartpole.main(args)
    assert exited.value.code == 2
    lines = [line for line in capsys.readouterr().err.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], lines
    assert not glob.glob(os.path.join(str(tmp_path), "*")), "nothing is written on bad input"


def test_bad_input_on_the_command_line_exits_2_with_one_line_and_no_traceback(tmp_path):
    result = run_script(tmp_path, "--obs-type", "state", "--num-envs", "0", check=False)
    assert result.returncode == 2
    lines = [line for line in result.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0] == "error: --num-envs must be > 0, got 0", result.stderr
    assert not glob.glob(os.path.join(str(tmp_path), "*")), "nothing is written on bad input"


def test_missing_gl_backend_says_what_to_do(tmp_path):
    env = dict(os.environ, MUJOCO_GL="nosuchbackend")
    cmd = [sys.executable, os.path.join(ROOT, "gsf_ppo_cartpole.py"), "--run-dir", str(tmp_path), *SMALL]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert result.returncode == 2
    assert "no working OpenGL backend" in result.stderr and "--obs-type state" in result.stderr
    assert "Traceback" not in result.stderr


def test_corrupted_checkpoint_is_refused(tmp_path):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"GSFPPO-CKPT-v1\n" + b"\x00" * 10)
    result = run_script(tmp_path / "r", "--obs-type", "state", "--resume", str(bad), check=False)
    assert result.returncode == 2 and "truncated" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("goal_conditioned", [True, False])
def test_no_goal_conditioning_cuts_the_goal_out_of_the_policy(tmp_path, goal_conditioned):
    """--no-goal-conditioned (ablation): the first layers' goal columns never get a gradient, so Adam's
    second moment for them stays exactly 0; with goal conditioning it does not."""
    sys.path.insert(0, ROOT)
    from common.checkpoint import load_checkpoint

    flag = "--goal-conditioned" if goal_conditioned else "--no-goal-conditioned"
    run_script(tmp_path, "--obs-type", "state", "--vector-env", "sync", "--total-timesteps", "2000", flag)
    checkpoint = load_checkpoint(os.path.join(only_run_dir(tmp_path), "last.ckpt"))
    latent_dim, stack = checkpoint["args"]["latent_dim"], checkpoint["args"]["latent_stack"]
    # Adam's state is keyed by the parameter's position in agent.parameters() (the Agent has no buffers).
    position = {name: i for i, name in enumerate(checkpoint["agent"])}
    for first_layer in ("critic.0.weight", "actor_mean.0.weight"):
        second_moment = checkpoint["optimizer"]["state"][position[first_layer]]["exp_avg_sq"]
        goal_columns, stack_columns = second_moment[:, stack * latent_dim :], second_moment[:, : stack * latent_dim]
        assert stack_columns.abs().sum() > 0
        assert (goal_columns.abs().sum() > 0) == goal_conditioned, first_layer


@pytest.mark.parametrize("end_on_reach", [False, True])
def test_a_goal_is_kept_to_the_horizon_unless_end_attempt_on_reach(tmp_path, end_on_reach):
    """With a horizon longer than an episode, an attempt ends only with its episode (SPEC 4: goals are picked at
    episode start and every horizon), so the attempts recorded are the episodes played after the warm-up; with
    --end-attempt-on-reach each reached goal ends one more."""
    from common.checkpoint import load_checkpoint

    flag = "--end-attempt-on-reach" if end_on_reach else "--no-end-attempt-on-reach"
    run_script(tmp_path, "--obs-type", "state", "--vector-env", "sync", "--goal-horizon", "100000",
               "--competence-window", "50", flag)
    run_dir = only_run_dir(tmp_path)
    history = load_checkpoint(os.path.join(run_dir, "last.ckpt"))["competence"]["history"]
    attempts = sum(len(h) for h in history)
    episodes = len(scalars(run_dir).Scalars("charts/episodic_return"))  # the random phase ends none (1000 steps)
    assert episodes >= 2
    if end_on_reach:
        assert attempts > episodes
    else:
        assert attempts == episodes


def test_vae_updates_per_rollout_zero_and_vae_freeze_step_stop_the_vae(tmp_path):
    """Runs of one seed ending at 3000 and 4000 env steps. With 0 VAE updates per rollout both end with the
    warm-up's VAE; with --vae-freeze-step 2500 both end with one VAE that is not the warm-up's (it learned
    online until step 2500); without a freeze the 4000-step run's VAE has trained past it. The logged KL
    stays a measurement (> 0), not the 0 of an empty loop. --no-anneal-lr: the annealed learning rate
    depends on the run's length, so runs of different lengths would part before step 2500."""
    from common.checkpoint import load_checkpoint

    def final_vae(name, steps, *flags):
        run_script(tmp_path / name, "--obs-type", "state", "--vector-env", "sync", "--total-timesteps", steps,
                   "--no-anneal-lr", *flags)
        run_dir = only_run_dir(tmp_path / name)
        assert all(e.value > 0 for e in scalars(run_dir).Scalars("vae/kl")), name
        return load_checkpoint(os.path.join(run_dir, "last.ckpt"))["vae"]

    def same(a, b):
        return all(torch.equal(a[k], b[k]) for k in a)

    warm_up_only = final_vae("warm3000", "3000", "--vae-updates-per-rollout", "0")
    warm_up_only_longer = final_vae("warm4000", "4000", "--vae-updates-per-rollout", "0")
    frozen_at_2500 = final_vae("frozen3000", "3000", "--vae-freeze-step", "2500")
    frozen_at_2500_longer = final_vae("frozen4000", "4000", "--vae-freeze-step", "2500")
    never_frozen = final_vae("online4000", "4000")
    assert same(warm_up_only, warm_up_only_longer)
    assert same(frozen_at_2500, frozen_at_2500_longer)
    assert not same(frozen_at_2500, warm_up_only)
    assert not same(never_frozen, frozen_at_2500_longer)
