"""Does the pixel VAE see the pole? The cartpole VAE alone, trained on fixed frames, probed on held-out ones.

    python benchmarks/vae_probe.py                                  # the thesis's loss: BCE, beta 4
    python benchmarks/vae_probe.py --foreground-weight 15           # the reconstruction weighted toward what moves
    python benchmarks/vae_probe.py --frames random --beta 1         # frames of a random-action policy instead
    python benchmarks/vae_probe.py --checkpoint runs/<run>/last.ckpt  # probe a training run's VAE as it is

Frames: 12,000 renders (`--num-frames`) of gsf_ppo_cartpole.py's camera, either at uniformly random
states (cart position in [-1, 1], pole angle in [-pi, pi]; every pole angle equally often) or along
random-action episodes (the pole mostly hanging, as in the agent's random phase). The VAE (the script's
PixelVAE and vae_loss, Adam at `--lr`, 1e-3 by default, batch 32) trains on the first five sixths (10,000)
and the rest (2,000) is held out. Printed: the KL on the held-out frames, per dimension and in all, and
two probes from mu to the pole's (cos, sin) and the cart position: a ridge fit (linear R^2) and a
10-nearest-neighbour regression (kNN R^2, which reads what the latent carries even where it is not linear). With `--checkpoint` the VAE
is the one a cartpole pixel run saved (no training here): what the policy's input carried at that step.
About 2 minutes per 1,000 updates on 2 CPU cores.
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
from common.checkpoint import load_checkpoint  # noqa: E402
from common.envs import DMCEnv  # noqa: E402

def render_frames(kind: str, num_frames: int, render_quality: str = "fast") -> tuple[np.ndarray, np.ndarray]:
    """(frames (N, 3, 64, 64) uint8, targets (N, 3): cos, sin of the pole angle and the cart position)."""
    env = DMCEnv("cartpole", "swingup", render_quality=render_quality)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    frames, targets = [], []
    for i in range(num_frames):
        if kind == "uniform":
            with env.physics.reset_context():
                env.physics.named.data.qpos["slider"] = rng.uniform(-1.0, 1.0)
                env.physics.named.data.qpos["hinge_1"] = rng.uniform(-np.pi, np.pi)
            frame = env.render().transpose(2, 0, 1).copy()  # render() reuses its buffer
        else:
            if i % 500 == 0:
                env.reset(seed=i)
            frame, *_ = env.step(rng.uniform(-1.0, 1.0, size=1))
        angle = float(env.physics.named.data.qpos["hinge_1"][0])
        frames.append(frame)
        targets.append([np.cos(angle), np.sin(angle), float(env.physics.named.data.qpos["slider"][0])])
    env.close()
    return np.stack(frames), np.array(targets)


def load_run_vae(path: str):
    """The VAE of a gsf_ppo_cartpole.py pixel checkpoint, a label naming it and its step, and the run's
    render quality (the probe's frames must look like the run's)."""
    checkpoint = load_checkpoint(path)
    run_args = checkpoint["args"]
    if run_args["obs_type"] != "pixels" or run_args["edges"]:
        raise SystemExit(f"error: {path} is not an RGB pixel run (obs_type {run_args['obs_type']}, "
                         f"edges {run_args['edges']}); the probe renders RGB frames")
    vae = gsf.PixelVAE(3, run_args["latent_dim"])
    vae.load_state_dict(checkpoint["vae"])
    return vae, f"checkpoint={path} step={checkpoint['global_step']}", run_args["render_quality"]


def r2(prediction: torch.Tensor, target: torch.Tensor) -> list:
    residual = ((prediction - target) ** 2).sum(0)
    total = ((target - target.mean(0)) ** 2).sum(0)
    return (1 - residual / total).tolist()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", choices=["uniform", "random"], default="uniform", help="which frames (see above)")
    parser.add_argument("--updates", type=int, default=1000, help="VAE updates (the scripts' warm-up is 1,000)")
    parser.add_argument("--beta", type=float, default=4.0, help="beta of the ELBO")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (the scripts' --vae-lr)")
    parser.add_argument("--foreground-weight", type=float, default=0.0, help="as the scripts' flag (0: plain BCE)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the VAE's init and batches")
    parser.add_argument("--num-frames", type=int, default=12_000, help="frames rendered; the last sixth is held out")
    parser.add_argument("--checkpoint", default=None, help="probe this cartpole pixel run's VAE instead of training one")
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    if args.checkpoint is not None:
        vae, label, render_quality = load_run_vae(args.checkpoint)
        updates = 0
    else:
        vae, updates, render_quality = gsf.PixelVAE(3, 32), args.updates, "fast"
        label = (f"beta={args.beta} foreground_weight={args.foreground_weight} updates={args.updates} lr={args.lr} "
                 f"seed={args.seed}")

    frames, targets = render_frames(args.frames, args.num_frames, render_quality)
    num_train = args.num_frames * 5 // 6
    x_train = torch.as_tensor(frames[:num_train], dtype=torch.float32) / 255.0
    x_test = torch.as_tensor(frames[num_train:], dtype=torch.float32) / 255.0
    y_train, y_test = torch.as_tensor(targets[:num_train]), torch.as_tensor(targets[num_train:])
    mean_frame = x_train.mean(0)  # what the scripts' FrameBuffer.mean_obs() holds

    optimizer = torch.optim.Adam(vae.parameters(), lr=args.lr)
    start = time.time()
    for update in range(updates):
        batch = x_train[rng.integers(0, num_train, 32)]
        weight = gsf.foreground_weight(batch, mean_frame, args.foreground_weight) if args.foreground_weight else None
        loss, _, _ = gsf.vae_loss(vae, batch, args.beta, weight)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    with torch.no_grad():
        mu_train = torch.cat([vae.encode(chunk)[0] for chunk in x_train[:4000].split(500)]).double()
        mu_test, logvar_test = vae.encode(x_test)
        kl_per_dim = (-0.5 * (1 + logvar_test - mu_test.pow(2) - logvar_test.exp())).mean(0)
        kl = kl_per_dim.sum().item()
        mu_test = mu_test.double()
    fit_y = y_train[:4000]
    # ridge probe, the same regulariser as the scripts' linear_probe_r2
    a = torch.cat([mu_train, torch.ones(len(mu_train), 1, dtype=torch.float64)], 1)
    b = torch.cat([mu_test, torch.ones(len(mu_test), 1, dtype=torch.float64)], 1)
    gram = a.T @ a
    ridge = 1e-3 * gram.diagonal().mean() * torch.eye(a.shape[1], dtype=torch.float64)
    linear = r2(b @ torch.linalg.solve(gram + ridge, a.T @ fit_y), y_test)
    neighbours = torch.cdist(mu_test, mu_train).topk(10, largest=False).indices
    knn = r2(fit_y[neighbours].mean(1), y_test)
    # a beta-VAE uses few of its dimensions; the rest sit at the prior and carry nothing (yet the scripts
    # standardise every dimension of mu before the policy sees it)
    used = int((kl_per_dim > 0.1).sum())
    print(f"held-out KL per dimension (nats, largest first): "
          f"{' '.join(f'{v:.2f}' for v in kl_per_dim.sort(descending=True).values.tolist())} "
          f"({used} of {len(kl_per_dim)} dimensions over 0.1)")
    print(f"frames={args.frames} {label}: held-out KL {kl:.2f} nats | linear R^2 cos/sin/cart {linear[0]:.2f}/{linear[1]:.2f}/"
          f"{linear[2]:.2f} | kNN R^2 {knn[0]:.2f}/{knn[1]:.2f}/{knn[2]:.2f} | {time.time() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
