"""What a run's TensorBoard log says about why its returns are what they are.

    python benchmarks/diagnose.py runs/<run> [runs/<other run> ...]

Per run, the mean of each diagnostic over each quarter of training (by env step): eval return, PPO's
explained variance and entropy, the VAE's reconstruction loss, KL and linear-probe R^2, how often goal
attempts succeed, and each term of the reward of eq. 4.9 *with its weight applied*, beside the task reward,
so their sizes compare directly (the log holds the unweighted terms; the weights come from the run's args).
"""

import argparse
import json
import os

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROWS = [  # (label, TensorBoard tag)
    ("eval return", "eval/episodic_return"),
    ("explained variance", "losses/explained_variance"),
    ("policy entropy", "losses/entropy"),
    ("approx KL (PPO)", "losses/approx_kl"),
    ("VAE recon loss", "vae/recon_loss"),
    ("VAE KL (nats)", "vae/kl"),
    ("VAE probe R^2 (rollout)", "vae/probe_r2"),
    ("VAE probe R^2 (eval)", "eval/probe_r2"),
    ("goal reach rate", "goals/reach_rate"),
    ("goal competence", "goals/competence_mean"),
]
# (label, tag, weight as a function of the run's args): the reward of eq. 4.9 term by term
REWARD_TERMS = [
    ("w1*alpha*novelty", "intrinsic/novelty", lambda a: a["w1"] * a["alpha"]),
    ("w2*beta_lp*LP", "intrinsic/learning_progress", lambda a: a["w2"] * a["beta_lp"]),
    ("w_goal*goal term", "intrinsic/goal_term", lambda a: a["w_goal"]),
    ("extrinsic_coef*task", "reward/extrinsic", lambda a: a["extrinsic_coef"]),
]


def quarter_means(events, last_step: int) -> list:
    """Mean value of the events in each quarter of [0, last_step]; nan where a quarter has none."""
    steps = np.array([e.step for e in events])
    values = np.array([e.value for e in events], dtype=float)
    edges = np.linspace(0, last_step, 5)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (steps > lo) & (steps <= hi) & np.isfinite(values)
        out.append(float(values[inside].mean()) if inside.any() else float("nan"))
    return out


def diagnose(run_dir: str) -> str:
    history_path = os.path.join(run_dir, "eval_history.json")
    if not os.path.isfile(history_path):
        raise SystemExit(f"{run_dir}: no eval_history.json (not a finished run folder?)")
    args = json.load(open(history_path))["args"]
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    last_step = max(e.step for e in acc.Scalars("charts/SPS"))
    lines = [f"{run_dir}  (beta {args['beta']}, {last_step:,} env steps)",
             f"{'':22s}" + "".join(f"{f'Q{i + 1}':>10s}" for i in range(4))]
    rows = [(label, tag, None) for label, tag in ROWS] + REWARD_TERMS
    for label, tag, weight in rows:
        if tag not in tags:
            continue
        means = quarter_means(acc.Scalars(tag), last_step)
        scale = 1.0 if weight is None else weight(args)
        lines.append(f"{label:22s}" + "".join(f"{m * scale:10.4f}" for m in means))
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", help="run folders (runs/<run>) holding a TensorBoard log")
    for run_dir in parser.parse_args().run_dirs:
        print(diagnose(run_dir))
        print()


if __name__ == "__main__":
    main()
