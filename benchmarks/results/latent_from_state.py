"""One-off diagnosis (README, Results, "How smooth the code is"): how much of each standardised latent the policy reads
a smooth function of cartpole's positions explains, on random states held out from the fit.

    python benchmarks/results/latent_from_state.py RUN/final.ckpt [--states 8000]

A frame is a deterministic function of the cart's position and the pole's angle, so each latent (mu of q(z|x)) is
too; what this measures is how smooth that function is. Each state is drawn at random (as random_state_probe.py:
x ~ U(-1.5, 1.5), angle ~ U(-pi, pi)) and rendered once; the frame goes through the checkpoint's VAE and is
standardised by the run's latent statistics, as the policy reads it. A ridge fit and an MLP (2 x 256 tanh, 3,000
Adam steps) from (x, cos, sin) to the 32 standardised latents are fit on 80% of the states and scored on the rest.
Per latent it prints the run's raw std (the scale standardisation divides by), the VAE's KL on these frames (nats;
near 0: a collapsed dimension) and the held-out R^2; then the share of the standardised latents' variance the fit
leaves unexplained: that share is what the policy sees as a function of the frame it cannot learn smoothly.
About 1 min on 2 cores at 8,000 states.
"""

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from random_state_probe import load_pixel_vae, mlp_r2, random_state_sequences, ridge_r2  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a cartpole pixel run's checkpoint (final.ckpt or last.ckpt)")
    parser.add_argument("--states", type=int, default=8000, help="random states, one frame each (80%% fit, 20%% scored)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random states")
    args = parser.parse_args()

    run, vae, mean, std = load_pixel_vae(args.checkpoint)

    # one frame per state: no action is taken, so the frame shows exactly the drawn positions
    frames, states = random_state_sequences(args.states, 1, 1, np.random.default_rng(args.seed))
    with torch.no_grad():
        mu, logvar = vae.encode(torch.as_tensor(frames[:, 0], dtype=torch.float32) / 255.0)
    mu, logvar = mu.numpy().astype(np.float64), logvar.numpy().astype(np.float64)
    kl_per_dim = (-0.5 * (1 + logvar - mu ** 2 - np.exp(logvar))).mean(0)
    latents = ((mu - mean) / std).clip(-10, 10)
    positions = states[:, 0, :3]  # x, cos, sin
    positions = (positions - positions.mean(0)) / positions.std(0)
    num_train = int(0.8 * args.states)
    fits = {"ridge": ridge_r2(positions, latents, num_train), "mlp": mlp_r2(positions, latents, num_train)}

    held_out_var = latents[num_train:].var(0)
    print(f"{args.checkpoint}: beta {run['beta']}, {args.states} random states, held-out R^2 ({args.states - num_train})")
    print(f"{'latent':>6s} {'raw std':>8s} {'KL':>7s} {'var':>6s} {'ridge':>7s} {'mlp':>7s}")
    for i in np.argsort(-kl_per_dim):
        print(f"{i:6d} {std[i]:8.3f} {kl_per_dim[i]:7.3f} {held_out_var[i]:6.2f} "
              f"{fits['ridge'][i]:7.3f} {fits['mlp'][i]:7.3f}")
    active = kl_per_dim > 0.1
    for name, r2 in fits.items():
        unexplained = ((1 - r2) * held_out_var).sum() / held_out_var.sum()
        unexplained_collapsed = ((1 - r2) * held_out_var)[~active].sum() / held_out_var.sum()
        print(f"{name}: unexplained share of the standardised latents' variance {unexplained:.3f} "
              f"(of which in the {int((~active).sum())} dimensions with KL < 0.1 nats: {unexplained_collapsed:.3f})")
    print(f"dimensions with KL > 0.1 nats: {int(active.sum())} of {len(active)}; total KL {kl_per_dim.sum():.2f} nats; "
          f"standardised variance on these frames {held_out_var.sum():.1f} (the run's own frames: {len(active)})")


if __name__ == "__main__":
    main()
