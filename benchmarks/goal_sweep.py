"""Does the goal steer the policy? A cartpole run's policy, conditioned on each of its goals in turn.

    python benchmarks/goal_sweep.py --checkpoint runs/<run>/final.ckpt [--episodes 3]

The evaluation conditions the policy on one goal, the task goal (SPEC sec. 8); training conditions it on goals picked by
learning progress (thesis 4.2.2). This benchmark plays `--episodes` episodes with the run's mean action (the evaluation's
policy) for every goal of the run's goal space, and once more with zeros in the goal slot (what the
`--no-goal-conditioned` ablation feeds), the same episode seeds for every row. Per row it prints the task return, the
share of decisions whose latent lies inside the conditioned goal's reach radius (the attempt's success test, 4.3.3), the
share inside the task goal's radius, and the share with the pole upright (cos theta > 0.9). The summary line sets the
time spent in a goal's radius when conditioned on it beside the time spent in that same radius when conditioned on
the other goals: a policy the goal steers spends more time in the goal it is given; one that ignores it, the same.
It also sets the attempts that reach the goal given (the training's success test: the latent enters the goal's radius
within `goal_horizon` decisions) beside the attempts that reach another goal: what the reach rate of a policy blind to
its goal would be, by chance.
Pixel runs (RGB, not `--edges`) and state or position runs: the run's own VAE encodes what its env gives, as training
did. About 2 minutes on 2 CPU cores for 16 goals x 3 episodes from pixels, seconds from the state.
"""

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import gsf_ppo_cartpole as gsf  # noqa: E402
from benchmarks.velocity_probe import rebuild_policy  # noqa: E402
from common.checkpoint import load_checkpoint  # noqa: E402
from common.envs import DMCEnv  # noqa: E402


def load_run(path: str) -> dict:
    checkpoint = load_checkpoint(path)
    if checkpoint["args"]["obs_type"] == "pixels" and checkpoint["args"]["edges"]:
        raise SystemExit(f"error: {path} is an --edges run; the sweep renders RGB frames only")
    return checkpoint


@torch.no_grad()
def sweep(checkpoint: dict, episodes: int, seed: int) -> list:
    """One row per condition (each goal, then zeros): returns per episode, and per decision whether the latent lies
    inside each goal's radius (decisions, goals) and whether the pole is upright (decisions,)."""
    run_args = checkpoint["args"]
    stack_size, latent_dim = run_args["latent_stack"], run_args["latent_dim"]
    vae, agent, normalise = rebuild_policy(checkpoint)

    obs_type = run_args["obs_type"]
    if obs_type != "pixels":  # the script's vae_input: the state vector standardised by the run's running statistics
        obs_rms = checkpoint["normalisers"]["obs"]
        obs_mean = torch.as_tensor(obs_rms["mean"], dtype=torch.float32)
        obs_std = torch.as_tensor(np.sqrt(obs_rms["var"] + 1e-8), dtype=torch.float32)

    def encode(obs):
        x = torch.as_tensor(obs[None], dtype=torch.float32)
        x = x / 255.0 if obs_type == "pixels" else ((x - obs_mean) / obs_std).clamp(-10, 10)
        return vae.encode(x)[0][0]

    centroids = torch.as_tensor(checkpoint["goal_space"]["centroids"], dtype=torch.float32)
    radius = torch.as_tensor(checkpoint["goal_space"]["radius"], dtype=torch.float32)
    env = DMCEnv("cartpole", "swingup", obs_type=obs_type, action_repeat=run_args["action_repeat"],
                 render_quality=run_args["render_quality"])
    rows = []
    for condition in range(len(centroids) + 1):
        # the goal slot as policy_input fills it: the standardised centroid, or zeros (the ablation's input)
        goal_input = normalise(centroids[condition][None]) if condition < len(centroids) else torch.zeros(1, latent_dim)
        returns, inside, upright, episode_of = [], [], [], []
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            z = encode(obs)
            stack = z.repeat(stack_size, 1)[None]  # as the script's start_stack
            episode_return, done = 0.0, False
            while not done:
                action = agent.actor_mean(torch.cat([normalise(stack).flatten(1), goal_input], dim=1))
                obs, reward, terminated, truncated, _ = env.step(action.clamp(-1, 1)[0].numpy())
                episode_return += reward
                done = terminated or truncated
                z = encode(obs)
                stack = torch.cat([stack[:, 1:], z[None, None]], dim=1)
                inside.append(((z - centroids).norm(dim=1) <= radius).numpy())
                upright.append(np.cos(env.physics.named.data.qpos["hinge_1"][0]) > 0.9)
                episode_of.append(episode)
            returns.append(episode_return)
        rows.append({"returns": np.array(returns), "inside": np.array(inside), "upright": np.array(upright),
                     "episode": np.array(episode_of)})
    env.close()
    return rows


def attempt_success(row: dict, goal: int, horizon: int) -> float:
    """Share of attempts at `goal` that succeed by the training's test (4.3.3): each episode cut into windows of
    `horizon` decisions from its start, an attempt succeeds if the latent enters the goal's radius in its window."""
    hits = []
    for episode in np.unique(row["episode"]):
        inside = row["inside"][row["episode"] == episode, goal]
        hits += [inside[start : start + horizon].any() for start in range(0, len(inside), horizon)]
    return float(np.mean(hits))


def given_and_other(matrix: np.ndarray) -> tuple:
    """Mean of matrix[c, g] over c == g (the goal given) and over c != g (another goal given), where row c is the
    goal the policy is conditioned on and column g the goal measured."""
    off_diagonal = ~np.eye(len(matrix), dtype=bool)
    return float(np.mean(np.diag(matrix))), float(np.mean(matrix[off_diagonal]))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a gsf_ppo_cartpole.py run's checkpoint (its policy plays)")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per goal, the same seeds for every goal")
    parser.add_argument("--seed", type=int, default=777, help="seed of the first episode (the next add 1, 2, ...)")
    args = parser.parse_args()
    if args.episodes < 1:
        raise SystemExit("error: --episodes must be >= 1")
    torch.set_num_threads(1)  # one frame at a time: more threads only add their overhead (and slow a run beside it)
    start = time.time()
    checkpoint = load_run(args.checkpoint)
    task_goal = int(checkpoint["goal_space"]["task_goal"])
    rows = sweep(checkpoint, args.episodes, args.seed)
    num_goals = len(rows) - 1
    print(f"checkpoint={args.checkpoint} step={checkpoint['global_step']}: {num_goals} goals x {args.episodes} "
          f"episodes, mean action", flush=True)
    for condition, row in enumerate(rows):
        name = f"goal {condition:2d}" + (" (task)" if condition == task_goal else "       ") if condition < num_goals \
            else "zeros         "
        own = f"{100 * row['inside'][:, condition].mean():4.0f}%" if condition < num_goals else "    -"
        print(f"{name} | return {row['returns'].mean():6.1f} (episodes {', '.join(f'{r:.0f}' for r in row['returns'])}) | "
              f"in its goal's radius {own} | in the task goal's {100 * row['inside'][:, task_goal].mean():4.0f}% | "
              f"pole upright {100 * row['upright'].mean():4.0f}%", flush=True)
    # occupancy[c, g]: share of decisions inside goal g's radius while conditioned on goal c
    occupancy = np.stack([row["inside"].mean(0) for row in rows[:num_goals]])
    given, others = given_and_other(occupancy)
    # success[c, g]: attempts at goal g that would succeed while the policy is conditioned on goal c. A policy
    # that ignores its goal succeeds as often at the goal it is given as at any other: the training's reach rate
    # is then what chance gives.
    horizon = checkpoint["args"]["goal_horizon"]
    success = np.array([[attempt_success(row, g, horizon) for g in range(num_goals)] for row in rows[:num_goals]])
    success_given, success_others = given_and_other(success)
    goal_returns = np.array([row["returns"].mean() for row in rows[:num_goals]])
    print(f"summary | time in a goal's radius when given it {100 * given:.1f}%, when given another goal "
          f"{100 * others:.1f}% | return over goals {goal_returns.min():.1f}-{goal_returns.max():.1f} "
          f"(task goal {goal_returns[task_goal]:.1f}, zeros {rows[-1]['returns'].mean():.1f}) | "
          f"attempts ({horizon} decisions) reaching the goal given {100 * success_given:.1f}%, another goal "
          f"{100 * success_others:.1f}% | {time.time() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
