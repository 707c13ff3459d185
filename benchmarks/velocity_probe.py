"""Does the policy's input carry the pole's velocity? A cartpole pixel run's latents, probed along its own episodes.

    python benchmarks/velocity_probe.py --checkpoint runs/<run>/last.ckpt
    python benchmarks/velocity_probe.py --checkpoint runs/<run>/last.ckpt --vae other_run/last.ckpt  # another VAE, same frames

A frame shows where the cart and the pole are, not how fast they move: from pixels the policy and the critic must read
the velocities off the stack of `latent_stack` latents (SPEC: time-stacking, thesis 4.1.1). This benchmark plays
`--episodes` episodes with the run's own policy (actions sampled as in training, conditioned on the task goal, the run's
action repeat and render quality), encodes every frame with the run's VAE (or `--vae`'s) and fits MLP probes the size of
the critic (2 x `--hidden` tanh) on the first three quarters of the episodes, scoring R^2 on the held-out quarter
(whole episodes held out: neighbouring frames are near copies). Printed:
  * from the stack of latents: the cart's velocity and the pole's angular velocity;
  * the same from the stack of the true positions (cart x, cos and sin of the pole angle): the ceiling, what a
    perfect encoder of one frame would give the stack; and from those positions with Gaussian noise of std
    `--position-noise` added (what `position_mimic.py --noise-std` shows a position-mode agent);
  * from the newest latent alone: cos and sin of the pole angle and the cart position;
  * how often the cart is at the frame's edge (|x| > 1.5: camera 0 shows the whole cart up to about 1.45, the rail
    ends at 1.8), and two of the probes' R^2 on the held-out decisions in view and at the edge, apart.
`--mean-action` plays the evaluation's policy (the mean action) instead. About 5 minutes on 2 CPU cores (280 s measured) for the
default 96 episodes; fewer starve the velocity probes (one run's pole-velocity R^2: 0.40 at 24 episodes, 0.83 at 96).
"""

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

import gsf_ppo_cartpole as gsf  # noqa: E402
from common.checkpoint import load_checkpoint  # noqa: E402
from common.envs import DMCEnv  # noqa: E402


# Camera 0 shows the whole cart up to |x| ~1.45 (rendered at 64x64: from there its pixels leave the frame, by 1.8,
# where the rail ends, they are gone). Beyond it a frame shows little or nothing of the pole.
FRAME_EDGE = 1.5


def load_pixel_run(path: str) -> dict:
    checkpoint = load_checkpoint(path)
    run_args = checkpoint["args"]
    if run_args["obs_type"] != "pixels" or run_args["edges"]:
        raise SystemExit(f"error: {path} is not an RGB pixel run (obs_type {run_args['obs_type']}, "
                         f"edges {run_args['edges']}); the probe renders RGB frames")
    return checkpoint


def rebuild_policy(checkpoint: dict):
    """The run's VAE, its actor-critic and its latent standardisation (the script's normalise_latent)."""
    run_args = checkpoint["args"]
    stack_size, latent_dim = run_args["latent_stack"], run_args["latent_dim"]
    if run_args["obs_type"] == "pixels":
        vae = gsf.PixelVAE(3, latent_dim)
    else:  # state or position: the MLP VAE, its input size that of the run's observation normaliser
        vae = gsf.StateVAE(len(checkpoint["normalisers"]["obs"]["mean"]), latent_dim, run_args["state_decoder_std"])
    vae.load_state_dict(checkpoint["vae"])
    agent = gsf.Agent((stack_size + 1) * latent_dim, 1, run_args["hidden_size"])
    agent.load_state_dict(checkpoint["agent"])
    rms = checkpoint["normalisers"]["latent"]
    mean = torch.as_tensor(rms["mean"], dtype=torch.float32)
    std = torch.as_tensor(np.sqrt(rms["var"] + 1e-8), dtype=torch.float32)

    def normalise(z):
        return ((z - mean) / std).clamp(-10, 10)

    return vae, agent, normalise


@torch.no_grad()
def play(checkpoint: dict, episodes: int, seed: int, mean_action: bool = False):
    """Frames (N, 3, 64, 64), true state (N, 5: cart x, cos, sin, cart velocity, pole angular velocity) and
    the episode index (N,) of every decision of `episodes` episodes of the run's own policy."""
    run_args = checkpoint["args"]
    stack_size = run_args["latent_stack"]
    vae, agent, normalise = rebuild_policy(checkpoint)

    goal_space = checkpoint["goal_space"]
    goal = goal_space["centroids"][goal_space["task_goal"]][None]
    env = DMCEnv("cartpole", "swingup", obs_type="pixels", action_repeat=run_args["action_repeat"],
                 render_quality=run_args["render_quality"])
    torch.manual_seed(seed)
    frames, states, episode_of = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        z = vae.encode(torch.as_tensor(obs[None], dtype=torch.float32) / 255.0)[0]
        stack = z.repeat(stack_size, 1)[None]  # as the script's start_stack
        done = False
        while not done:
            qpos, qvel = env.physics.named.data.qpos, env.physics.named.data.qvel
            angle = float(qpos["hinge_1"][0])
            states.append([qpos["slider"][0], np.cos(angle), np.sin(angle), qvel["slider"][0], qvel["hinge_1"][0]])
            frames.append(obs.copy())
            episode_of.append(episode)
            policy_input = torch.cat([normalise(stack).flatten(1), normalise(goal)], dim=1)
            action = agent.actor_mean(policy_input) if mean_action else agent.get_action_and_value(policy_input)[0]
            obs, _, terminated, truncated, _ = env.step(action.clamp(-1, 1)[0].numpy())
            done = terminated or truncated
            z = vae.encode(torch.as_tensor(obs[None], dtype=torch.float32) / 255.0)[0]
            stack = torch.cat([stack[:, 1:], z[None]], dim=1)
    env.close()
    return np.stack(frames), np.array(states), np.array(episode_of)


def stacked(values: np.ndarray, episode_of: np.ndarray, size: int) -> np.ndarray:
    """[v_{t-size+1}, ..., v_t] per decision, the episode's first value repeated before its start (start_stack)."""
    _, episode_start = np.unique(episode_of, return_index=True)  # episodes are numbered 0, 1, ... in play order
    first = episode_start[episode_of]
    index = np.arange(len(values))
    return np.concatenate([values[np.maximum(index - size + 1 + k, first)] for k in range(size)], axis=1)


def probe(inputs: np.ndarray, target: np.ndarray, held_out: np.ndarray, hidden: int, epochs: int) -> np.ndarray:
    """Predictions on the held-out decisions of an MLP (2 x hidden, tanh; full-batch Adam 1e-3) fit on the others."""
    fit = ~held_out
    x = (inputs - inputs[fit].mean(0)) / (inputs[fit].std(0) + 1e-6)
    x, y = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(target, dtype=torch.float32)
    y_mean, y_std = y[fit].mean(), y[fit].std()
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(x.shape[1], hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 1))
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(epochs):
        loss = (net(x[fit]).squeeze(1) - (y[fit] - y_mean) / y_std).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        return (net(x[held_out]).squeeze(1) * y_std + y_mean).numpy()


def r2(prediction: np.ndarray, target: np.ndarray) -> float:
    return float(1 - np.mean((prediction - target) ** 2) / np.var(target)) if len(target) > 1 else float("nan")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a gsf_ppo_cartpole.py pixel run's checkpoint (its policy plays)")
    parser.add_argument("--vae", default=None, help="encode the same frames with this checkpoint's VAE instead")
    parser.add_argument("--episodes", type=int, default=96, help="episodes played; the last quarter is held out")
    parser.add_argument("--seed", type=int, default=100, help="seed of the episodes and the policy's action noise")
    parser.add_argument("--hidden", type=int, default=256, help="width of the probe MLP (the scripts' --hidden-size)")
    parser.add_argument("--epochs", type=int, default=1000, help="full-batch Adam steps per probe")
    parser.add_argument("--mean-action", action="store_true", help="play the mean action (the evaluation's policy)")
    parser.add_argument("--position-noise", type=float, default=0.1, help="std of the noise on the noisy-position stack")
    args = parser.parse_args()
    if args.episodes < 2:
        raise SystemExit("error: --episodes must be >= 2 (a quarter of them, at least one, is held out)")
    if args.position_noise < 0:
        raise SystemExit("error: --position-noise must be >= 0")
    start = time.time()
    checkpoint = load_pixel_run(args.checkpoint)
    run_args = checkpoint["args"]
    frames, states, episode_of = play(checkpoint, args.episodes, args.seed, args.mean_action)
    encoder = load_pixel_run(args.vae) if args.vae else checkpoint
    vae = gsf.PixelVAE(3, run_args["latent_dim"])
    vae.load_state_dict(encoder["vae"])
    with torch.no_grad():
        latents = torch.cat([vae.encode(torch.as_tensor(chunk, dtype=torch.float32) / 255.0)[0]
                             for chunk in np.array_split(frames, max(1, len(frames) // 500))]).numpy()
    held_out = episode_of >= args.episodes - max(1, args.episodes // 4)
    size = run_args["latent_stack"]
    latent_stack = stacked(latents, episode_of, size)
    position_stack = stacked(states[:, :3], episode_of, size)
    noise = np.random.default_rng(args.seed).normal(0.0, args.position_noise, states[:, :3].shape)
    noisy_position_stack = stacked(states[:, :3] + noise, episode_of, size)

    at_edge = np.abs(states[held_out, 0]) > FRAME_EDGE  # of the held-out decisions
    predictions = {}

    def held_out_r2(name, inputs, column, where=None):
        if (name, column) not in predictions:
            predictions[name, column] = probe(inputs, states[:, column], held_out, args.hidden, args.epochs)
        prediction, target = predictions[name, column], states[held_out, column]
        return r2(prediction, target) if where is None else r2(prediction[where], target[where])

    from_latents = [held_out_r2("latent stack", latent_stack, 3), held_out_r2("latent stack", latent_stack, 4)]
    from_positions = [held_out_r2("positions", position_stack, 3), held_out_r2("positions", position_stack, 4)]
    from_noisy = [held_out_r2("noisy positions", noisy_position_stack, column) for column in (3, 4)]
    newest = [held_out_r2("newest", latents, column) for column in (1, 2, 0)]
    edge_share = float(np.mean(np.abs(states[:, 0]) > FRAME_EDGE))
    label = f"checkpoint={args.checkpoint} step={checkpoint['global_step']}"
    if args.vae:
        label += f" vae={args.vae} step={encoder['global_step']}"
    print(f"{label}: {args.episodes} episodes ({len(frames)} decisions, action repeat {run_args['action_repeat']}, "
          f"stack {size}), held-out R^2 | latent stack cart-vel/pole-vel {from_latents[0]:.2f}/{from_latents[1]:.2f} | "
          f"true-position stack {from_positions[0]:.2f}/{from_positions[1]:.2f} | with noise std {args.position_noise:g} "
          f"{from_noisy[0]:.2f}/{from_noisy[1]:.2f} | newest latent cos/sin/cart "
          f"{newest[0]:.2f}/{newest[1]:.2f}/{newest[2]:.2f} | {time.time() - start:.0f} s", flush=True)
    split = [(held_out_r2("newest", latents, 1, where), held_out_r2("latent stack", latent_stack, 4, where))
             for where in (~at_edge, at_edge)]
    print(f"cart at the frame's edge (|x| > {FRAME_EDGE}) in {100 * edge_share:.0f}% of decisions | held-out R^2 in view / "
          f"at the edge ({int((~at_edge).sum())} / {int(at_edge.sum())} decisions): newest latent cos "
          f"{split[0][0]:.2f} / {split[1][0]:.2f}, latent stack pole-vel {split[0][1]:.2f} / {split[1][1]:.2f}", flush=True)


if __name__ == "__main__":
    main()
