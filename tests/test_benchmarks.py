"""The throughput benchmark runs end to end and prints what its docstring promises."""

import dataclasses
import os
import re
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_throughput_prints_rates_breakdown_and_ratio():
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "throughput.py"), "--script", "gsf_ppo_cartpole.py",
           "--obs-type", "state", "--decisions", "256", "--repeats", "2",
           "--script-flags=--torch-threads 1 --num-envs 2 --num-steps 64 --vector-env sync"]
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    lines = result.stdout.strip().splitlines()
    assert re.fullmatch(r"ratio \d+\.\d\d", lines[-1]), lines[-1]
    assert len([line for line in lines if line.startswith("repeat ")]) == 2
    table = {line.split()[0]: line for line in lines if re.match(r"^[a-z_]+ +\d+\.\d%", line)}
    assert {"env", "encode", "policy", "ppo_update", "vae_update", "total"} <= set(table), table
    assert float(table["total"].split()[1].rstrip("%")) == 100.0


def test_diagnose_prints_quarter_means_with_the_reward_weights_applied(tmp_path):
    """diagnose.py on a short real run: its reward rows are the logged terms times the run's weights."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    run = [sys.executable, os.path.join(ROOT, "gsf_ppo_cartpole.py"), "--run-dir", str(tmp_path), "--obs-type",
           "state", "--vector-env", "sync", "--total-timesteps", "4000", "--random-steps", "1000",
           "--vae-warmup-updates", "10", "--num-envs", "2", "--num-steps", "64", "--eval-every", "2000",
           "--eval-episodes", "1", "--torch-threads", "1", "--w-goal", "0.3", "--checkpoint-every", "0"]
    subprocess.run(run, check=True, capture_output=True, env=env, cwd=ROOT, timeout=600)
    (run_dir,) = [os.path.join(tmp_path, d) for d in os.listdir(tmp_path)]
    result = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "diagnose.py"), run_dir],
                            capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    rows = {line[:22].strip(): line[22:].split() for line in result.stdout.splitlines()[2:] if line.strip()}
    assert {"eval return", "explained variance", "VAE KL (nats)", "w_goal*goal term", "extrinsic_coef*task"} <= set(rows)
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    goal_term = acc.Scalars("intrinsic/goal_term")
    # the last quarter's mean of the goal term, weighted by --w-goal 0.3
    steps = max(e.step for e in acc.Scalars("charts/SPS"))
    q4 = [e.value for e in goal_term if e.step > 0.75 * steps]
    assert abs(float(rows["w_goal*goal term"][3]) - 0.3 * sum(q4) / len(q4)) < 1e-3


def test_ablate_records_each_run_and_skips_what_is_recorded(tmp_path):
    small = ("--obs-type state --vector-env sync --torch-threads 1 --random-steps 1000 --vae-warmup-updates 10 "
             "--num-envs 2 --num-steps 64 --eval-episodes 1 --num-goals 8 --kmeans-sample 256")
    record = str(tmp_path / "ablation.json")
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "ablate.py"), "gsf_ppo_cartpole.py", "--total-timesteps",
           "3000", "--eval-every", "1000", "--variants", "full", "plain-ppo-on-latents", "--record", record,
           f"--flags={small}", "--run-dir", str(tmp_path / "runs")]
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    import json

    variants = json.load(open(record))["variants"]
    assert set(variants) == {"full", "plain-ppo-on-latents"}
    assert "--no-goal-conditioned" in variants["plain-ppo-on-latents"]["flags"]
    steps = [e["step"] for e in variants["full"]["seeds"]["1"]["evals"]]
    assert len(steps) >= 2 and steps[-1] >= 3000, steps
    assert "| plain-ppo-on-latents |" in result.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert again.stdout.count("already recorded, skipped") == 2
    # a row recorded under other script defaults stops the sweep before it runs anything, the record untouched ...
    recorded = json.load(open(record))
    recorded["variants"]["full"]["defaults"]["action_repeat"] += 1
    json.dump(recorded, open(record, "w"))
    before = open(record).read()
    refused = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert refused.returncode == 2 and "rows full were recorded under other" in refused.stdout, refused.stdout[-2000:]
    assert open(record).read() == before
    # ... and with --replace-stale that row is run afresh, the other row kept
    third = subprocess.run(cmd + ["--replace-stale"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert third.returncode == 0 and third.stdout.count("already recorded, skipped") == 1, third.stdout[-2000:]
    assert "plain-ppo-on-latents seed 1: already recorded, skipped" in third.stdout
    assert json.load(open(record))["variants"]["full"]["defaults"]["action_repeat"] == recorded["variants"]["full"][
        "defaults"]["action_repeat"] - 1


def test_ablation_table_pairs_each_row_with_the_full_method_on_shared_seeds():
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import ablate

    def run(*last_third):  # nine evals: the score is the mean of the last three
        return {"evals": [{"episodic_return": r} for r in (0.0,) * 6 + last_third]}

    record = {"variants": {
        "full": {"flags": [], "seeds": {"1": run(100, 100, 100), "2": run(200, 200, 200), "3": run(300, 300, 300)}},
        # seeds 1 and 2 are shared: differences -10 and -30, mean -20, sample std 20 / sqrt(2), its error / sqrt(2) = 10
        "no-novelty": {"flags": [], "seeds": {"1": run(90, 90, 90), "2": run(170, 170, 170), "4": run(0, 0, 0)}},
        "no-lp": {"flags": [], "seeds": {"5": run(50, 50, 50)}},
        "pure-intrinsic": {"flags": [], "seeds": {"3": run(320, 300, 310)}},
    }}
    rows = {line.split(" | ")[0][2:]: line.split(" | ") for line in ablate.table(record).splitlines()
            if line.startswith("| ") and not line.startswith("| variant")}
    assert rows["full"][4] == "–"
    assert rows["no-novelty"][4] == "-20.0 ± 10.0 (2)"
    assert rows["no-novelty"][3] == f"{np.mean([90, 170, 0]):.1f} ± {np.std([90, 170, 0]):.1f}"
    assert rows["no-lp"][4] == "no shared seed"
    assert rows["pure-intrinsic"][4] == "+10.0 (1)"


def test_ablation_table_names_rows_recorded_under_earlier_defaults():
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import ablate

    run = {"evals": [{"episodic_return": 1.0}] * 3}
    today = {"num_goals": 4, "goal_conditioned": True, "beta": 4.0, "end_attempt_on_reach": False}
    record = {"variants": {
        "full": {"flags": [], "defaults": {"num_goals": 16, "goal_conditioned": False, "beta": 4.0}, "seeds": {"1": run}},
        "no-novelty": {"flags": [], "defaults": dict(today), "seeds": {"1": run}},
    }}
    lines = ablate.table(record, today).splitlines()
    assert ("full: recorded under other script defaults than today's; add `--no-goal-conditioned --num-goals 16` "
            "to rerun them (fields the record predates: end_attempt_on_reach)") in lines
    assert not any(line.startswith("no-novelty") or line.startswith("every row") for line in lines)
    record["variants"]["no-novelty"]["defaults"] = record["variants"]["full"]["defaults"]
    assert any(line.startswith("every row: recorded under other") for line in ablate.table(record, today).splitlines())
    assert "recorded under" not in ablate.table(record)  # no defaults given: nothing to compare with


def test_vae_probe_prints_kl_and_both_probes():
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "vae_probe.py"), "--num-frames", "600", "--updates", "5",
           "--foreground-weight", "15"]
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    line = result.stdout.strip().splitlines()[-1]
    match = re.search(r"held-out KL (\S+) nats \| linear R\^2 cos/sin/cart (\S+)/(\S+)/(\S+) \| "
                      r"kNN R\^2 (\S+)/(\S+)/(\S+)", line)
    assert match, line
    kl, *r2 = map(float, match.groups())
    assert kl >= 0 and all(value <= 1 for value in r2)
    # the cart moves across the frame: even a barely trained encoder's neighbours agree on where it is
    assert r2[5] > 0.8, line


def test_vae_probe_reads_a_runs_checkpoint(tmp_path):
    import torch

    import gsf_ppo_cartpole as gsf
    from common.checkpoint import save_checkpoint

    paths = []
    for seed in (0, 1):  # two VAEs, two checkpoints
        torch.manual_seed(seed)
        paths.append(tmp_path / f"pixels{seed}.ckpt")
        vae = gsf.PixelVAE(3, 32)
        with torch.no_grad():  # three dimensions pushed off the prior: KL 0.5 * b^2 = 4.5, 2.0, 0.5 nats
            vae.to_mu.weight[5:8] = 0
            vae.to_mu.bias[5:8] = torch.tensor([3.0, 2.0, 1.0])
        save_checkpoint({"args": dataclasses.asdict(gsf.Args()), "global_step": 1234 + seed,
                         "vae": vae.state_dict()}, str(paths[-1]))
    state = tmp_path / "state.ckpt"
    save_checkpoint({"args": dataclasses.asdict(gsf.Args(obs_type="state")), "global_step": 1, "vae": {}}, str(state))
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "vae_probe.py"), "--num-frames", "600", "--checkpoint"]
    lines = []
    for path in paths:
        result = subprocess.run(cmd + [str(path)], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
        assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
        *_, per_dim, summary = result.stdout.strip().splitlines()
        lines.append(summary)
        assert f"checkpoint={path} step=" in lines[-1] and "kNN R^2" in lines[-1], lines[-1]
        # the per-dimension KLs are the total's parts: 32 of them, largest first, summing to it
        values = [float(v) for v in per_dim.split(": ")[1].split(" (")[0].split()]
        total = float(summary.split("held-out KL ")[1].split(" nats")[0])
        assert len(values) == 32 and values == sorted(values, reverse=True), per_dim
        assert abs(sum(values) - total) <= 32 * 0.005 + 0.005, (sum(values), total)
        assert np.allclose(values[:3], [4.5, 2.0, 0.5], atol=0.1), per_dim  # the untouched dims add their own ~0
        assert "(3 of 32 dimensions over 0.1)" in per_dim, per_dim
    # each probe measures the saved VAE itself (a VAE trained here from --seed would print the same twice)
    assert lines[0].split(": held-out")[1].split(" | ")[:3] != lines[1].split(": held-out")[1].split(" | ")[:3]
    refused = subprocess.run(cmd + [str(state)], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert refused.returncode != 0 and "not an RGB pixel run" in refused.stderr


def test_velocity_probe_reads_velocities_off_a_stack(tmp_path):
    import torch

    import gsf_ppo_cartpole as gsf
    from common.checkpoint import save_checkpoint

    args = gsf.Args(hidden_size=64)
    torch.manual_seed(0)
    vae, agent = gsf.PixelVAE(3, args.latent_dim), gsf.Agent((args.latent_stack + 1) * args.latent_dim, 1, 64)
    latent = {"mean": np.zeros(args.latent_dim), "var": np.ones(args.latent_dim), "count": 1.0}
    goal_space = {"centroids": torch.zeros(args.num_goals, args.latent_dim), "task_goal": 0}
    path = tmp_path / "pixels.ckpt"
    save_checkpoint({"args": dataclasses.asdict(args), "global_step": 4321, "vae": vae.state_dict(),
                     "agent": agent.state_dict(), "normalisers": {"latent": latent}, "goal_space": goal_space}, str(path))
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "velocity_probe.py"), "--checkpoint", str(path),
           "--episodes", "4", "--hidden", "64", "--epochs", "600"]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    line, edge_line = result.stdout.strip().splitlines()[-2:]
    match = re.search(rf"step=4321: 4 episodes \(500 decisions, action repeat 8, stack {args.latent_stack}\), "
                      r"held-out R\^2 \| latent stack cart-vel/pole-vel (\S+)/(\S+) \| true-position stack (\S+)/(\S+) \| "
                      r"with noise std 0.1 (\S+)/(\S+) \| newest latent cos/sin/cart (\S+)/(\S+)/(\S+)", line)
    assert match, line
    latent_cart, latent_pole, true_cart, true_pole, *_ = map(float, match.groups())
    # stacked positions a decision apart fix both velocities (finite differences): a misaligned stack or target fails
    assert true_cart > 0.85 and true_pole > 0.85, line
    # an untrained encoder's latents carry far less of the pole's motion than the true positions do
    assert latent_pole < true_pole - 0.2, line
    edge = re.search(r"in (\d+)% of decisions \| held-out R\^2 in view / at the edge \((\d+) / (\d+) decisions\)",
                     edge_line)
    assert edge and int(edge.group(2)) + int(edge.group(3)) == 125, edge_line  # the held-out episode, split
    # --vae encodes the same frames with another checkpoint's VAE: the episodes (and so the true-position probe) stay,
    # the latents' probes change; noise of std 2 on the positions must blur the velocities they give
    torch.manual_seed(1)
    other = tmp_path / "other.ckpt"
    save_checkpoint({"args": dataclasses.asdict(args), "global_step": 99, "vae": gsf.PixelVAE(3, args.latent_dim).state_dict()},
                    str(other))
    again = subprocess.run(cmd + ["--vae", str(other), "--position-noise", "2"], capture_output=True, text=True, env=env,
                           cwd=ROOT, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    again_line = again.stdout.strip().splitlines()[-2]
    assert f"vae={other} step=99" in again_line, again_line
    first_parts, again_parts = line.split("held-out")[1].split(" | "), again_line.split("held-out")[1].split(" | ")
    assert again_parts[2] == first_parts[2], again_line  # true-position stack: the same frames were played
    assert again_parts[1] != first_parts[1] and again_parts[4] != first_parts[4], again_line  # another encoder
    noisy_pole = float(re.search(r"with noise std 2 \S+/(\S+)", again_line).group(1))
    assert noisy_pole < true_pole - 0.2, again_line
    state = tmp_path / "state.ckpt"
    save_checkpoint({"args": dataclasses.asdict(gsf.Args(obs_type="state")), "global_step": 1}, str(state))
    refused = subprocess.run(cmd[:2] + ["--checkpoint", str(state)], capture_output=True, text=True, env=env, cwd=ROOT,
                             timeout=600)
    assert refused.returncode != 0 and "not an RGB pixel run" in refused.stderr


def test_goal_sweep_feeds_each_goal_and_zeros(tmp_path):
    import torch

    import gsf_ppo_cartpole as gsf
    from common.checkpoint import save_checkpoint

    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    outputs = {}
    # a pixel run's policy blind to its goal and one driven by it; a state run's, driven by it (its own VAE and
    # observation normaliser encode the state vector, as in training)
    for obs_type, name in (("pixels", "blind"), ("pixels", "steered"), ("state", "steered")):
        args = gsf.Args(hidden_size=64, num_goals=3, obs_type=obs_type)
        stack_dim = args.latent_stack * args.latent_dim
        torch.manual_seed(0)
        vae = gsf.PixelVAE(3, args.latent_dim) if obs_type == "pixels" else gsf.StateVAE(5, args.latent_dim)
        normalisers = {"latent": {"mean": np.zeros(args.latent_dim), "var": np.ones(args.latent_dim), "count": 1.0},
                       "obs": {"mean": np.zeros(5), "var": np.ones(5), "count": 1.0}}
        goal_space = {"centroids": 3 * torch.randn(args.num_goals, args.latent_dim), "radius": torch.full((3,), 1e3),
                      "task_goal": 1}
        agent = gsf.Agent(stack_dim + args.latent_dim, 1, 64)
        with torch.no_grad():
            first, last = agent.actor_mean[0], agent.actor_mean[-1]
            if name == "blind":  # an actor that ignores the goal slot: every row must play the same episodes
                first.weight[:, stack_dim:] = 0
            else:  # an actor driven by the goal slot alone, its actions inside the bounds (-1, 1)
                first.weight[:, :stack_dim] = 0
                last.weight.mul_(50)
        path = tmp_path / f"{obs_type}_{name}.ckpt"
        save_checkpoint({"args": dataclasses.asdict(args), "global_step": 99, "vae": vae.state_dict(),
                         "agent": agent.state_dict(), "normalisers": normalisers, "goal_space": goal_space},
                        str(path))
        result = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "goal_sweep.py"), "--checkpoint",
                                 str(path), "--episodes", "1"], capture_output=True, text=True, env=env, cwd=ROOT,
                                timeout=600)
        assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
        lines = result.stdout.strip().splitlines()
        assert lines[0].endswith("step=99: 3 goals x 1 episodes, mean action"), lines[0]
        assert [line.split(" | ")[0].strip() for line in lines[1:5]] == ["goal  0", "goal  1 (task)", "goal  2", "zeros"]
        # every decision lies inside the radius of 1e3, whatever the goal
        assert all("in the task goal's  100%" in line for line in lines[1:5]), lines
        assert lines[5].startswith("summary | time in a goal's radius when given it 100.0%, when given another goal "
                                   "100.0% | return over goals "), lines[5]
        assert f"attempts ({args.goal_horizon} decisions) reaching the goal given 100.0%, another goal 100.0%" in lines[5]
        outputs[obs_type, name] = [float(re.search(r"return +(\S+)", line).group(1)) for line in lines[1:5]]
    assert len(set(outputs["pixels", "blind"])) == 1, outputs  # the goal slot is all that differs between rows
    for obs_type in ("pixels", "state"):  # and it is fed: each goal plays a different episode
        assert len(set(outputs[obs_type, "steered"][:3])) == 3, outputs
    edges = tmp_path / "edges.ckpt"
    save_checkpoint({"args": dataclasses.asdict(gsf.Args(edges=True)), "global_step": 1}, str(edges))
    refused = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "goal_sweep.py"), "--checkpoint",
                              str(edges)], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert refused.returncode != 0 and "an --edges run" in refused.stderr


def test_goal_sweep_attempts_are_windows_of_the_horizon_within_each_episode():
    from benchmarks.goal_sweep import attempt_success

    # two episodes of 5 and 3 decisions, goal 1 entered at decision 3 of the first and decision 0 of the second
    inside = np.zeros((8, 2), dtype=bool)
    inside[3, 1] = inside[5, 1] = True
    row = {"inside": inside, "episode": np.array([0, 0, 0, 0, 0, 1, 1, 1])}
    # horizon 2: windows [0, 1] [2, 3] [4] | [0, 1] [2] -> hits in the 2nd and the 4th of 5
    assert attempt_success(row, 1, 2) == 2 / 5
    # horizon 4: [0-3] [4] | [0-2] -> a window never spans two episodes
    assert attempt_success(row, 1, 4) == 2 / 3
    assert attempt_success(row, 0, 2) == 0.0


def test_goal_sweep_summary_sets_the_goal_given_apart_from_the_others():
    from benchmarks.goal_sweep import given_and_other

    # rows: the goal the policy is given; columns: the goal measured. The two means differ, so a summary that
    # swapped "given" and "another goal" fails here.
    matrix = np.array([[0.9, 0.1, 0.3], [0.2, 0.6, 0.0], [0.5, 0.4, 0.3]])
    given, other = given_and_other(matrix)
    assert given == pytest.approx(0.6)  # (0.9 + 0.6 + 0.3) / 3
    assert other == pytest.approx(0.25)  # (0.1 + 0.3 + 0.2 + 0.0 + 0.5 + 0.4) / 6


def test_velocity_probe_frame_edge_is_where_the_cart_leaves_the_picture():
    from benchmarks.velocity_probe import FRAME_EDGE
    from common.envs import DMCEnv

    env = DMCEnv("cartpole", "swingup", obs_type="pixels")
    env.reset(seed=0)

    def cart_pixels(x: float) -> int:
        """Pixels that differ from a frame with the cart far out of the picture (pole hanging)."""
        frames = []
        for position in (x, 10.0):
            with env.physics.reset_context():
                env.physics.named.data.qpos["slider"] = position
                env.physics.named.data.qpos["hinge_1"] = np.pi
            frames.append(env.render().astype(int))
        return int((np.abs(frames[0] - frames[1]).sum(-1) > 60).sum())

    whole = cart_pixels(0.0)
    assert whole > 30  # the cart and the hanging pole are drawn
    assert cart_pixels(FRAME_EDGE - 0.1) >= 0.9 * whole  # inside the edge: the whole cart is in the picture
    assert cart_pixels(1.8) <= 0.25 * whole  # at the rail's end: (almost) all of it has left
    env.close()


def test_position_mimic_hides_the_pole_past_the_edge_and_adds_seeded_noise(monkeypatch):
    from benchmarks.position_mimic import degrade, install
    from common import envs

    in_view, at_edge = np.array([1.0, 0.6, 0.8], np.float32), np.array([-1.6, 0.6, 0.8], np.float32)
    np.testing.assert_array_equal(degrade(in_view, None, 1.45, 0.0), in_view)
    np.testing.assert_array_equal(degrade(at_edge, None, 1.45, 0.0), np.float32([-1.6, 0.0, 0.0]))
    noisy = np.stack([degrade(in_view, rng, None, 0.05) for rng in [np.random.default_rng(0)] for _ in range(4000)])
    assert abs(float((noisy - in_view).std()) - 0.05) < 0.003 and abs(float((noisy - in_view).mean())) < 0.003

    # Patched env: the position vector itself changes, reproducibly per reset seed; restored after the test.
    monkeypatch.setattr(envs.DMCEnv, "reset", envs.DMCEnv.reset)
    monkeypatch.setattr(envs.DMCEnv, "_observation", envs.DMCEnv._observation)
    obs_clean, _ = envs.DMCEnv("cartpole", "swingup", obs_type="position").reset(seed=3)
    install(hide_pole_beyond=0.0, noise_std=0.0)
    obs_hidden, _ = envs.DMCEnv("cartpole", "swingup", obs_type="position").reset(seed=3)
    assert obs_clean[0] != 0 and np.any(obs_clean[1:] != 0)
    np.testing.assert_array_equal(obs_hidden, [obs_clean[0], 0.0, 0.0])
    install(hide_pole_beyond=None, noise_std=0.1)  # stacks on the hiding: hidden pole, then noise
    first, second = (envs.DMCEnv("cartpole", "swingup", obs_type="position") for _ in range(2))
    np.testing.assert_array_equal(first.reset(seed=5)[0], second.reset(seed=5)[0])
    # The pole entries are now pure noise: another seed must draw other noise.
    assert not np.array_equal(first.reset(seed=5)[0][1:], first.reset(seed=6)[0][1:])
    with pytest.raises(SystemExit, match="position mode"):
        envs.DMCEnv("cartpole", "swingup", obs_type="state").reset(seed=0)


def test_position_mimic_runs_the_script_with_the_pole_hidden(tmp_path):
    """A real short run through the mimic: with the pole always hidden its eval probe cannot read the pole
    (the same run without the mimic reads R² 0.65 / 0.69 at its two evals, checked); bad calls are refused."""
    import json

    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    mimic = [sys.executable, os.path.join(ROOT, "benchmarks", "position_mimic.py")]
    flags = ["--obs-type", "position", "--vector-env", "sync", "--total-timesteps", "4000", "--random-steps", "1000",
             "--vae-warmup-updates", "50", "--num-envs", "2", "--num-steps", "64", "--eval-every", "2000",
             "--eval-episodes", "1", "--torch-threads", "1", "--checkpoint-every", "0", "--run-dir", str(tmp_path)]
    result = subprocess.run(mimic + ["--hide-pole-beyond", "0", "gsf_ppo_cartpole.py", *flags],
                            capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    (run_dir,) = os.listdir(tmp_path)
    assert "gsf_ppo_cartpole_mimic_hide0__" in run_dir
    evals = json.load(open(tmp_path / run_dir / "eval_history.json"))["evals"]
    assert len(evals) == 2 and all(e["probe_r2"] < 0.3 for e in evals), [e["probe_r2"] for e in evals]

    for bad, message in [([], "nothing to degrade"), (["--noise-std", "-1"], "must be >= 0")]:
        refused = subprocess.run(mimic + bad + ["gsf_ppo_cartpole.py", *flags], capture_output=True, text=True,
                                 env=env, cwd=ROOT, timeout=60)
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr
    for script, obs in [("gsf_ppo_cartpole.py", "pixels"), ("gsf_ppo_hopper.py", "position")]:
        refused = subprocess.run(mimic + ["--noise-std", "0.1", script, "--obs-type", obs], capture_output=True,
                                 text=True, env=env, cwd=ROOT, timeout=60)
        assert refused.returncode == 2 and "error" in refused.stderr, refused.stderr
