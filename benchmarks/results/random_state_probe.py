"""One-off diagnosis (README, Results, "The true state at the thesis's control step"): how much of cartpole's true
state a pixel run's VAE puts in the policy's stack of latents, on states drawn at random, not along the run's episodes.

    python benchmarks/results/random_state_probe.py RUN/final.ckpt [--sequences 8000] [--action-repeat 2]

Each sequence sets the physics to a random state (cart x ~ U(-1.5, 1.5), pole angle ~ U(-pi, pi), x' ~ N(0, 1.5),
theta' ~ N(0, 4)), then renders the run's stack of `latent_stack` frames `--action-repeat` control steps apart under
uniform random actions (default: the run's own repeat). The frames go through the checkpoint's VAE (mu, standardised
by the run's latent statistics, as the policy reads them). Ridge and MLP probes (2 x 256 tanh, 3,000 Adam steps) are
fit on 80% of the sequences and scored (R^2) on the rest, for the newest state's x, cos, sin, x', theta'; the same
probes on the stack of true positions (x, cos, sin) give the ceiling of a perfect one-frame encoder.
`benchmarks/velocity_probe.py` probes along the run's own episodes instead. About 2 min on 2 cores at 8,000 sequences.
"""

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import gsf_ppo_cartpole as gsf  # noqa: E402
from common.checkpoint import load_checkpoint  # noqa: E402
from common.envs import DMCEnv  # noqa: E402

STATE_NAMES = ("x", "cos", "sin", "xdot", "thetadot")


def random_state_sequences(num_sequences: int, stack: int, action_repeat: int, rng: np.random.Generator):
    """Frames (n, stack, 3, 64, 64) uint8 and true states (n, stack, 5) of `num_sequences` random-start sequences."""
    env = DMCEnv("cartpole", "swingup", obs_type="pixels", action_repeat=action_repeat)
    env.reset(seed=0)
    physics = env.physics
    frames, states = [], []
    for _ in range(num_sequences):
        with physics.reset_context():
            physics.named.data.qpos["slider"] = rng.uniform(-1.5, 1.5)
            physics.named.data.qpos["hinge_1"] = rng.uniform(-np.pi, np.pi)
            physics.named.data.qvel["slider"] = rng.normal(0.0, 1.5)
            physics.named.data.qvel["hinge_1"] = rng.normal(0.0, 4.0)
        for k in range(stack):
            if k:
                action = rng.uniform(-1.0, 1.0, size=1)
                for _ in range(action_repeat):
                    physics.set_control(action)
                    physics.step()
            # the camera renders into one buffer: copy it before the next frame overwrites it
            frames.append(env.render().transpose(2, 0, 1).copy())
            angle = physics.named.data.qpos["hinge_1"][0]
            states.append([physics.named.data.qpos["slider"][0], np.cos(angle), np.sin(angle),
                           physics.named.data.qvel["slider"][0], physics.named.data.qvel["hinge_1"][0]])
    env.close()
    shape = (num_sequences, stack)
    return np.asarray(frames).reshape(*shape, 3, 64, 64), np.asarray(states, np.float64).reshape(*shape, 5)


def ridge_r2(inputs, targets, num_train, lam=1e-2):
    x = np.concatenate([inputs, np.ones((len(inputs), 1))], axis=1)
    weights = np.linalg.solve(x[:num_train].T @ x[:num_train] + lam * np.eye(x.shape[1]), x[:num_train].T @ targets[:num_train])
    residual = x[num_train:] @ weights - targets[num_train:]
    return 1 - (residual ** 2).mean(0) / targets[num_train:].var(0)


def mlp_r2(inputs, targets, num_train, steps=3000):
    torch.manual_seed(0)
    x, y = torch.tensor(inputs, dtype=torch.float32), torch.tensor(targets, dtype=torch.float32)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.Tanh(), torch.nn.Linear(256, 256),
                              torch.nn.Tanh(), torch.nn.Linear(256, y.shape[1]))
    optimizer = torch.optim.Adam(net.parameters(), 1e-3)
    for _ in range(steps):
        batch = torch.randint(0, num_train, (256,))
        loss = ((net(x[batch]) - y[batch]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        residual = net(x[num_train:]) - y[num_train:]
    return (1 - (residual ** 2).mean(0) / y[num_train:].var(0)).numpy()


def load_pixel_vae(path: str):
    """(the run's args, its VAE in eval mode, the latent mean and std the policy standardises by) from a pixel checkpoint."""
    checkpoint = load_checkpoint(path)
    run = checkpoint["args"]
    if run["obs_type"] != "pixels" or run["edges"]:
        raise SystemExit(f"error: {path} is not an RGB pixel run")
    vae = gsf.PixelVAE(3, run["latent_dim"])
    vae.load_state_dict(checkpoint["vae"])
    vae.eval()
    latent_stats = checkpoint["normalisers"]["latent"]
    return run, vae, np.asarray(latent_stats["mean"]), np.sqrt(np.asarray(latent_stats["var"]) + 1e-8)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a cartpole pixel run's checkpoint (final.ckpt or last.ckpt)")
    parser.add_argument("--sequences", type=int, default=8000, help="random-start sequences (80%% fit, 20%% scored)")
    parser.add_argument("--action-repeat", type=int, default=None, help="control steps between frames (default: the run's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random states and actions")
    args = parser.parse_args()

    run, vae, mean, std = load_pixel_vae(args.checkpoint)
    stack, repeat = run["latent_stack"], args.action_repeat or run["action_repeat"]

    frames, states = random_state_sequences(args.sequences, stack, repeat, np.random.default_rng(args.seed))
    with torch.no_grad():
        mu = vae.encode(torch.as_tensor(frames.reshape(-1, 3, 64, 64), dtype=torch.float32) / 255.0)[0].numpy()
    latents = ((mu - mean) / std).clip(-10, 10).reshape(args.sequences, stack, -1)
    targets = states[:, -1]
    targets = (targets - targets.mean(0)) / targets.std(0)
    num_train = int(0.8 * args.sequences)
    inputs = {
        "the newest latent": latents[:, -1],
        f"the stack of {stack} latents": latents.reshape(args.sequences, -1),
        f"the stack of {stack} true positions": states[:, :, :3].reshape(args.sequences, -1),
    }
    print(f"{args.checkpoint}: {args.sequences} random-start sequences of {stack} frames {repeat} control steps apart; "
          f"held-out R^2 ({args.sequences - num_train})")
    print(f"{'input':34s} {'probe':6s} " + " ".join(f"{name:>8s}" for name in STATE_NAMES))
    for name, x in inputs.items():
        for probe, fit in (("ridge", ridge_r2), ("mlp", mlp_r2)):
            print(f"{name:34s} {probe:6s} " + " ".join(f"{v:8.3f}" for v in fit(x, targets, num_train)), flush=True)


if __name__ == "__main__":
    main()
