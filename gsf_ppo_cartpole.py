"""GSF(ExO) with PPO on DeepMind Control cartpole swing-up, in one file.

Goal Space Formulation from External Observation (thesis ch. 4): a beta-VAE compresses camera
frames into a 32-d latent (sec. 4.1); k-means over the latents the agent has seen forms a goal
space (4.2); the agent picks goals by learning progress (4.2.2, 4.3.3), rewards itself for
novelty, learning progress and closing in on its goal, plus the task's own feedback (eq. 4.9),
and learns a goal-conditioned policy with PPO (4.4-4.5). Evaluation conditions the policy on the
"task goal", the goal whose cluster collected the most task reward (SPEC sec. 8).

Run:  python gsf_ppo_cartpole.py                      # pixels, 1M env steps
      python gsf_ppo_cartpole.py --obs-type state     # proprioceptive state, fast on a CPU

Choices this file makes where the thesis is silent (each is a flag):
  * Goals: 4 k-means centroids (16 before: four scored higher from pixels, README "Four goals as
    cartpole's default"), refreshed every 20k env steps, warm-started from the previous centroids
    so goal i stays goal i; reach radius = median member distance to the centroid.
  * An attempt at a goal lasts --goal-horizon decisions or to the episode's end, and succeeds if
    the latent enters the goal's radius on the way; the goal is kept after it is reached, so the
    policy also learns to stay there (--end-attempt-on-reach: the next goal at once).
  * Rewards are normalised by a running std of the discounted return (as CleanRL's
    NormalizeReward), computed here because the reward is built in this file, not by the env.
  * DMC episodes are cut at 1000 steps, never ended: the cut bootstraps from V(last state).
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from gymnasium.wrappers.utils import RunningMeanStd
from torch.distributions.normal import Normal

from common.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from common.envs import (
    GLBackendError,
    check_gl_backend,
    env_snapshots,
    make_vector_env,
    restore_env_snapshots,
)
from common.logging import PhaseTimer, ProgressLine, make_writer
from common.pictures import YELLOW, grid, label_above, label_below, save_png, scatter_map
from common.video import upscale, write_mp4

DOMAIN, TASK = "cartpole", "swingup"


@dataclass
class Args:
    # --- experiment ---
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """name of this experiment (part of the run folder's name)"""
    seed: int = 1
    """seed of the experiment (Python, NumPy, torch and the envs)"""
    torch_deterministic: bool = True
    """make torch use deterministic algorithms (identical runs for identical seeds on CPU)"""
    cuda: bool = True
    """use CUDA when it is available"""
    torch_threads: int = 0
    """torch intra-op CPU threads (0: torch's default, one per core)"""
    capture_video: bool = False
    """write eval episodes as mp4 (frame | VAE reconstruction | decoded goal) to the run folder"""
    save_model: bool = False
    """save the final checkpoint as runs/<run>/final.ckpt"""
    resume: Optional[str] = None
    """path of a checkpoint to continue from (its run folder is reused)"""
    checkpoint_every: int = 100_000
    """env steps between checkpoints in runs/<run>/last.ckpt (0: only at the end or on Ctrl-C)"""
    run_dir: str = "runs"
    """parent folder of the run folders"""
    eval_only: bool = False
    """load --resume PATH, run one evaluation (with --capture-video: write its mp4) and exit"""

    # --- environment [4.1.1, 4.6.3] ---
    obs_type: str = "pixels"
    """pixels (64x64 RGB camera 0), state (flattened proprioceptive vector) or position (state without velocities)"""
    render_quality: str = "fast"
    """fast (no shadows, reflections, multisampling; ~15x faster on CPU) or full (DMC's look)"""
    action_repeat: int = 8
    """control steps per decision, rewards summed [4.6.3]; thesis 2: 3 stacked frames then barely show velocity"""
    edges: bool = False
    """append a Canny edge map as a 4th channel [4.1.1 feature extraction]"""
    num_envs: int = 4
    """parallel environments"""
    vector_env: str = "async"
    """gymnasium vector env kind: async (one process per env) or sync"""
    total_timesteps: int = 1_000_000
    """environment steps (frames) of training, as DMC papers count them"""

    # --- beta-VAE [4.1.2, Table 4.1] ---
    latent_dim: int = 32
    """size of the VAE latent"""
    beta: float = 4.0
    """weight of the KL term of the ELBO (eq. 4.2)"""
    foreground_weight: float = 15.0
    """extra weight in the VAE's reconstruction loss on pixels unlike the buffer's mean frame (0: the thesis's BCE)"""
    vae_lr: float = 1e-4
    """Adam learning rate of the VAE; thesis 1e-3, which moves the policy's input faster than it can follow"""
    vae_batch_size: int = 32
    """frames per VAE update"""
    vae_buffer_size: int = 100_000
    """frames kept for VAE training and goal formation (thesis: 1M; 1M frames x 12 KB = 12 GB)"""
    random_steps: int = 10_000
    """env steps of uniform random actions before learning starts [Table 4.5 random exploration]"""
    vae_warmup_updates: int = 1_000
    """VAE updates on the random-phase frames before PPO starts"""
    vae_updates_per_rollout: int = 2
    """VAE updates after each PPO rollout (8 cost 21% of the loop's time, 2 cost 7%: benchmarks/throughput.py)"""
    vae_freeze_step: int = 0
    """env step from which the VAE stops learning, so the policy's input holds still (0: never, as the thesis)"""
    state_decoder_std: float = 0.03
    """std of the state VAE's Gaussian decoder (1.0 collapses the latent; 0.03 beat 0.1 on 9 of 10 seeds: README)"""

    # --- goal space [4.2] and learning progress [4.3.3] ---
    num_goals: int = 4
    """k of k-means: the number of goals (the thesis leaves k open; 4 beat 16 from pixels: README)"""
    goal_refresh_every: int = 20_000
    """env steps between k-means refreshes of the goal space"""
    kmeans_sample: int = 4_096
    """frames encoded for each k-means refresh"""
    kmeans_iters: int = 25
    """Lloyd iterations per refresh"""
    goal_horizon: int = 50
    """decisions an attempt at a goal lasts; it fails unless the goal is reached within them"""
    goal_epsilon: float = 0.2
    """probability mass spread uniformly over goals; the rest follows learning progress (1: uniform sampling)"""
    end_attempt_on_reach: bool = False
    """pick the next goal as soon as this one is reached, not at the horizon (SPEC 4; README: Results)"""
    goal_conditioned: bool = True
    """the policy sees the goal latent; --no-goal-conditioned feeds it zeros instead (ablation)"""
    competence_window: int = 10
    """attempts per window of C(g); LP(g) = |C(last window) - C(window before)| (eq. 4.5)"""

    # --- intrinsic reward [eq. 4.3, 4.4, 4.9] ---
    latent_stack: int = 5
    """latents the policy sees, newest last [4.1.1 time-stacking]; thesis 3 (5 measured better, README)"""
    w1: float = 1.0
    """w1 of eq. 4.9: weight of the goal-discovery (novelty) term"""
    alpha: float = 0.1
    """alpha of eq. 4.4: novelty scale (thesis range 0.1-1)"""
    w2: float = 1.0
    """w2 of eq. 4.9: weight of the learning-progress term"""
    beta_lp: float = 0.1
    """beta of eq. 4.9: learning-progress scale"""
    w_goal: float = 0.1
    """weight of the goal-pursuit term -||z' - z_g|| (normalised) [4.2.1]"""
    extrinsic_coef: float = 1.0
    """weight of the task reward C(z,t) of eq. 4.9 (0: pure intrinsic)"""
    novelty_k: int = 10
    """neighbours in the kNN novelty estimate"""
    novelty_memory: int = 10_000
    """recent latents kept for the kNN novelty estimate"""

    # --- PPO [2.6, 4.4-4.5, Table 4.3] ---
    num_steps: int = 256
    """decisions per env per rollout"""
    learning_rate: float = 3e-4
    """Adam learning rate of the actor-critic (thesis Table 4.3: 1e-3)"""
    anneal_lr: bool = True
    """anneal the actor-critic learning rate linearly to 0"""
    gamma: float = 0.99
    """discount factor [4.6.3]"""
    gae_lambda: float = 0.95
    """lambda of generalised advantage estimation"""
    num_minibatches: int = 4
    """minibatches per epoch (rollout 4x256 / 4 = 256 per minibatch; 16 of 64 made the update 2.8x slower)"""
    update_epochs: int = 10
    """epochs over each rollout (thesis Table 4.3: 50-100)"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    clip_coef: float = 0.2
    """PPO surrogate clipping"""
    clip_vloss: bool = True
    """clip the value loss as in the PPO paper's implementation"""
    ent_coef: float = 0.05
    """entropy bonus [4.6.3]"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""
    hidden_size: int = 256
    """width of the actor and critic MLPs"""

    # --- evaluation [4.6.3 step 7, 4.6.4] ---
    eval_every: int = 50_000
    """env steps between evaluations (0: only at the end)"""
    eval_episodes: int = 5
    """episodes per evaluation, run in parallel with the mean action and the task goal"""
    success_angle: float = 0.26
    """theta_max of eq. 4.13: pole within this many radians of upright (15 degrees)"""
    success_steps: int = 100
    """T_success of eq. 4.13: consecutive control steps the pole must stay upright"""


# ------------------------------------------------------------------------------------------------
# The task: metrics read inside the env process, what the latent should carry, the success rule
# ------------------------------------------------------------------------------------------------
def task_metrics(physics) -> dict:
    """Pole angle from upright in radians, wrapped to [-pi, pi] (0 = upright)."""
    angle = float(physics.named.data.qpos["hinge_1"][0])
    return {"pole_angle": float(np.arctan2(np.sin(angle), np.cos(angle)))}


def probe_targets(metrics: dict) -> np.ndarray:
    """What the latent should carry: cos and sin of the pole angle at the decision's last control
    step, (num_envs, 2). A linear probe from mu to these is logged as vae/probe_r2."""
    angle = metrics["pole_angle"][:, -1]
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of consecutive True values."""
    best = run = 0
    for value in mask:
        run = run + 1 if value else 0
        best = max(best, run)
    return best


def episode_success(trace: dict, args: Args) -> bool:
    """Eq. 4.13: |theta_t| <= theta_max for at least T_success consecutive control steps.
    `trace` holds one episode's metrics, one value per control step."""
    return longest_run(np.abs(trace["pole_angle"]) <= args.success_angle) >= args.success_steps


# === shared: plumbing ===
def step_metrics(info: dict, done: np.ndarray) -> dict:
    """{metric: (num_envs, action_repeat) values} of this step; an env whose episode just ended
    reports them in final_info (gymnasium's same-step autoreset)."""
    metrics = {}
    for key in set(info) | set(info.get("final_info", {})):
        if not key.startswith("metrics/"):
            continue
        values = np.array(info[key]) if key in info else np.zeros_like(info["final_info"][key])
        if done.any():
            values[done] = info["final_info"][key][done]
        metrics[key[len("metrics/") :]] = values
    return metrics


# === end shared ===


# === shared: vae ===
# ------------------------------------------------------------------------------------------------
# beta-VAE [4.1.2, Table 4.1] and its frame buffer
# ------------------------------------------------------------------------------------------------
class PixelVAE(nn.Module):
    """Table 4.1: 4 conv layers (32->256 filters, kernel 4, stride 2, ReLU) -> mu, log sigma^2;
    decoder: linear -> 4 transposed convs -> sigmoid. 64x64 in, 64x64 out."""

    def __init__(self, channels: int, latent_dim: int):
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv2d(channels, 32, 4, stride=2), nn.ReLU(),  # 64 -> 31
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),  # 31 -> 14
            nn.Conv2d(64, 128, 4, stride=2), nn.ReLU(),  # 14 -> 6
            nn.Conv2d(128, 256, 4, stride=2), nn.ReLU(),  # 6 -> 2
            nn.Flatten(),
        )
        self.to_mu = nn.Linear(256 * 2 * 2, latent_dim)
        self.to_logvar = nn.Linear(256 * 2 * 2, latent_dim)
        self.from_latent = nn.Linear(latent_dim, 1024)
        self.decoder = nn.Sequential(
            nn.ConvTranspose2d(1024, 128, 5, stride=2), nn.ReLU(),  # 1 -> 5
            nn.ConvTranspose2d(128, 64, 5, stride=2), nn.ReLU(),  # 5 -> 13
            nn.ConvTranspose2d(64, 32, 6, stride=2), nn.ReLU(),  # 13 -> 30
            nn.ConvTranspose2d(32, channels, 6, stride=2),  # 30 -> 64
        )

    def encode(self, x):
        h = self.encoder(x)
        return self.to_mu(h), self.to_logvar(h)

    def decode(self, z):
        return torch.sigmoid(self.decoder(self.from_latent(z)[:, :, None, None]))

    def reconstruction_loss(self, z, x, pixel_weight=None):
        """-log p(x|z) under a Bernoulli decoder, summed over pixels (each times its weight, if given)."""
        logits = self.decoder(self.from_latent(z)[:, :, None, None])
        nll = F.binary_cross_entropy_with_logits(logits, x, reduction="none")
        return (nll if pixel_weight is None else nll * pixel_weight).flatten(1).sum(1)


class StateVAE(nn.Module):
    """The same VAE for --obs-type state: MLP encoder and decoder, Gaussian decoder."""

    def __init__(self, obs_dim: int, latent_dim: int, decoder_std: float = 0.1, hidden: int = 256):
        super().__init__()
        self.decoder_std = decoder_std
        self.encoder = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.to_mu = nn.Linear(hidden, latent_dim)
        self.to_logvar = nn.Linear(hidden, latent_dim)
        self.decoder = nn.Sequential(
            nn.Linear(latent_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, obs_dim)
        )

    def encode(self, x):
        h = self.encoder(x)
        return self.to_mu(h), self.to_logvar(h)

    def decode(self, z):
        return self.decoder(z)

    def reconstruction_loss(self, z, x, pixel_weight=None):
        """-log p(x|z) under a Gaussian decoder of fixed std (up to a constant), summed over dims.
        The std sets how much reconstruction is worth against beta * KL: at std 1 a 5-d state is
        cheaper to forget than to encode and the latent collapses (measured: KL 0.000)."""
        return 0.5 * ((self.decoder(z) - x) / self.decoder_std).pow(2).sum(1)


def vae_loss(vae, x, beta: float, pixel_weight=None, sample: bool = True):
    """Negative ELBO of eq. 4.2: reconstruction + beta * KL(q(z|x) || N(0, I)), batch mean.
    `pixel_weight` (pixels only) scales each pixel's reconstruction term; None is the thesis's loss.
    sample=False reconstructs from mu: a measurement that draws no random numbers."""
    mu, logvar = vae.encode(x)
    z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu  # reparameterisation, eq. 4.1
    recon = vae.reconstruction_loss(z, x, pixel_weight).mean()
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(1)).mean()
    return recon + beta * kl, recon, kl


def foreground_weight(x: torch.Tensor, mean_frame: torch.Tensor, strength: float) -> torch.Tensor:
    """Per-pixel weight 1 + strength * |x - mean frame| (channel mean), (B, 1, H, W). Cartpole's pole
    is ~25 of 4,096 pixels: under the plain BCE it is cheaper to forget than to encode at beta 4
    (README: reconstructions without a pole). Pixels that differ from the buffer's mean frame are
    the ones that move, so weighting them makes the moving parts worth latent capacity."""
    return 1.0 + strength * (x - mean_frame).abs().mean(dim=1, keepdim=True)


class FrameBuffer:
    """Ring buffer of observations (uint8 frames or raw state vectors) and their task rewards,
    with the running sum of what it holds (for its mean frame)."""

    def __init__(self, capacity: int, obs_shape: tuple, dtype):
        self.obs = np.zeros((capacity, *obs_shape), dtype=dtype)
        self.task_reward = np.zeros(capacity, dtype=np.float32)
        self.obs_sum = np.zeros(obs_shape, dtype=np.float64)
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, obs: np.ndarray, task_reward: np.ndarray):
        for o, r in zip(obs, task_reward):
            if self.size == self.capacity:
                self.obs_sum -= self.obs[self.pos]  # the frame about to be overwritten
            self.obs_sum += o
            self.obs[self.pos], self.task_reward[self.pos] = o, r
            self.pos = (self.pos + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def sample_indices(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(0, self.size, size=n)

    def mean_obs(self) -> np.ndarray:
        return self.obs_sum / max(self.size, 1)

    def state_dict(self):
        # Tensors that share the arrays' memory: torch.save writes them without a copy (a pickled
        # 1.2 GB numpy buffer peaked at 12 GB resident). Valid until the next add(); saved at once.
        return {"obs": torch.from_numpy(self.obs[: self.size]),
                "task_reward": torch.from_numpy(self.task_reward[: self.size]), "size": self.size, "pos": self.pos}

    def load_state_dict(self, state):
        self.size, self.pos = state["size"], state["pos"]
        self.obs[: self.size], self.task_reward[: self.size] = np.asarray(state["obs"]), np.asarray(state["task_reward"])
        self.obs_sum = self.obs[: self.size].sum(axis=0, dtype=np.float64)


# === end shared ===


# === shared: goal space ===
# ------------------------------------------------------------------------------------------------
# Goal space [4.2]: k-means over latents, goals that keep their identity across refreshes
# ------------------------------------------------------------------------------------------------
def kmeans_plus_plus(points: torch.Tensor, k: int, generator: torch.Generator) -> torch.Tensor:
    """k-means++ seeding: each new centre drawn with probability proportional to d^2."""
    centres = [points[torch.randint(len(points), (1,), generator=generator)].squeeze(0)]
    for _ in range(k - 1):
        d2 = torch.cdist(points, torch.stack(centres)).min(1).values.pow(2)
        centres.append(points[torch.multinomial(d2 + 1e-12, 1, generator=generator)].squeeze(0))
    return torch.stack(centres)


def kmeans(points: torch.Tensor, init: torch.Tensor, iters: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Lloyd's algorithm from `init`. Returns (centroids, labels). Starting from the previous
    centroids keeps index i on the same region of latent space: the goal's identity. An empty
    cluster is re-seeded at the point farthest from its centroid."""
    centroids = init.clone()
    for _ in range(iters):
        distances = torch.cdist(points, centroids)
        labels = distances.argmin(1)
        for j in range(len(centroids)):
            members = points[labels == j]
            if len(members) > 0:
                centroids[j] = members.mean(0)
            else:
                farthest = distances.gather(1, labels[:, None]).squeeze(1).argmax()
                centroids[j] = points[farthest]
    labels = torch.cdist(points, centroids).argmin(1)
    return centroids, labels


class GoalSpace:
    """Goals = k-means centroids of encoded frames, each with a reach radius; the task goal is the
    cluster with the highest mean task reward (SPEC sec. 3, 8)."""

    def __init__(self, num_goals: int, latent_dim: int):
        self.centroids = torch.zeros(num_goals, latent_dim)
        self.radius = torch.ones(num_goals)
        self.cluster_reward = torch.zeros(num_goals)
        self.task_goal = 0
        self.initialised = False

    def refresh(self, latents: torch.Tensor, task_rewards: torch.Tensor, iters: int, generator: torch.Generator):
        k = len(self.centroids)
        init = self.centroids if self.initialised else kmeans_plus_plus(latents, k, generator)
        self.centroids, labels = kmeans(latents, init, iters)
        member_distance = (latents - self.centroids[labels]).norm(dim=1)
        for j in range(k):
            members = labels == j
            if members.any():
                self.radius[j] = member_distance[members].median()
                self.cluster_reward[j] = task_rewards[members].mean()
            else:
                self.radius[j], self.cluster_reward[j] = member_distance.median(), -float("inf")
        self.task_goal = int(self.cluster_reward.argmax())
        self.initialised = True
        return labels

    def state_dict(self):
        return {"centroids": self.centroids, "radius": self.radius, "cluster_reward": self.cluster_reward,
                "task_goal": self.task_goal, "initialised": self.initialised}

    def load_state_dict(self, state):
        for key, value in state.items():
            setattr(self, key, value)


# === end shared ===


# === shared: goal selection ===
# ------------------------------------------------------------------------------------------------
# Competence and learning progress [4.3.3, eq. 4.5-4.6], goal selection [4.2.2]
# ------------------------------------------------------------------------------------------------
class CompetenceTracker:
    """C(g) = successes / attempts over the last `window` attempts at g;
    LP(g) = |C(g) now - C(g) one window earlier| (eq. 4.5), 0 until 2 windows exist."""

    def __init__(self, num_goals: int, window: int):
        self.window = window
        self.history = [deque(maxlen=2 * window) for _ in range(num_goals)]

    def record(self, goal: int, success: bool):
        self.history[goal].append(float(success))

    def competence(self, goal: int) -> float:
        recent = list(self.history[goal])[-self.window :]
        return float(np.mean(recent)) if recent else 0.0

    def learning_progress(self, goal: int) -> float:
        h = list(self.history[goal])
        if len(h) < 2 * self.window:
            return 0.0
        return abs(float(np.mean(h[self.window :])) - float(np.mean(h[: self.window])))

    def all_lp(self) -> np.ndarray:
        return np.array([self.learning_progress(g) for g in range(len(self.history))])

    def all_competence(self) -> np.ndarray:
        return np.array([self.competence(g) for g in range(len(self.history))])

    def sample_goals(self, n: int, epsilon: float, rng: np.random.Generator) -> np.ndarray:
        """Goal probabilities: (1 - eps) * LP / sum(LP) + eps / K; uniform while all LP are 0."""
        lp = self.all_lp()
        k = len(lp)
        probs = np.full(k, 1.0 / k) if lp.sum() <= 0 else (1 - epsilon) * lp / lp.sum() + epsilon / k
        return rng.choice(k, size=n, p=probs)

    def state_dict(self):
        return {"history": [list(h) for h in self.history]}

    def load_state_dict(self, state):
        for h, saved in zip(self.history, state["history"]):
            h.clear()
            h.extend(saved)


# === end shared ===


# === shared: intrinsic reward ===
# ------------------------------------------------------------------------------------------------
# Novelty [eq. 4.4]: mean distance to the k nearest recent latents (as in APT)
# ------------------------------------------------------------------------------------------------
class NoveltyMemory:
    """FIFO memory of recent latents; novelty(z) = mean distance to its k nearest entries."""

    def __init__(self, capacity: int, latent_dim: int, k: int):
        self.latents = torch.zeros(capacity, latent_dim)
        self.capacity, self.k, self.size, self.pos = capacity, k, 0, 0

    def novelty(self, z: torch.Tensor) -> torch.Tensor:
        if self.size == 0:
            return torch.zeros(len(z))
        distances = torch.cdist(z, self.latents[: self.size])
        k = min(self.k, self.size)
        return distances.topk(k, dim=1, largest=False).values.mean(1)

    def add(self, z: torch.Tensor):
        for start in range(0, len(z), self.capacity):
            chunk = z[start : start + self.capacity]
            idx = (self.pos + torch.arange(len(chunk))) % self.capacity
            self.latents[idx] = chunk
            self.pos = int((self.pos + len(chunk)) % self.capacity)
            self.size = min(self.size + len(chunk), self.capacity)

    def state_dict(self):
        return {"latents": self.latents[: self.size].clone(), "size": self.size, "pos": self.pos}

    def load_state_dict(self, state):
        self.size, self.pos = state["size"], state["pos"]
        self.latents[: self.size] = state["latents"]


def rms_state(rms: RunningMeanStd) -> dict:
    return {"mean": rms.mean, "var": rms.var, "count": rms.count}


def load_rms(rms: RunningMeanStd, state: dict):
    rms.mean, rms.var, rms.count = state["mean"], state["var"], state["count"]


# === end shared ===


# === shared: agent ===
# ------------------------------------------------------------------------------------------------
# Goal-conditioned actor-critic [4.4-4.5, 4.6.2]
# ------------------------------------------------------------------------------------------------
def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    """pi(a | z_{t-K+1..t}, z_goal) and V(z_{t-K+1..t}, z_goal): Gaussian actions."""

    def __init__(self, input_dim: int, action_dim: int, hidden: int):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(input_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(input_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, action_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, action_dim))

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action=None):
        mean = self.actor_mean(x)
        dist = Normal(mean, self.actor_logstd.expand_as(mean).exp())
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(1), dist.entropy().sum(1), self.critic(x)


# === end shared ===


# === shared: start-up checks ===
# ------------------------------------------------------------------------------------------------
# Start-up checks: bad input fails here, in one line, before anything is built
# ------------------------------------------------------------------------------------------------
def validate_args(args: Args) -> Optional[str]:
    """The first problem with the flags, as one line, or None."""
    if args.obs_type not in ("pixels", "state", "position"):
        return f"--obs-type must be 'pixels', 'state' or 'position', got {args.obs_type!r}"
    if args.render_quality not in ("fast", "full"):
        return f"--render-quality must be 'fast' or 'full', got {args.render_quality!r}"
    if args.vector_env not in ("async", "sync"):
        return f"--vector-env must be 'async' or 'sync', got {args.vector_env!r}"
    positive = {"action_repeat", "num_envs", "total_timesteps", "latent_dim", "vae_batch_size", "vae_buffer_size",
                "num_goals", "goal_refresh_every", "kmeans_sample", "kmeans_iters", "goal_horizon",
                "competence_window", "latent_stack", "novelty_k", "novelty_memory", "num_steps", "num_minibatches",
                "update_epochs", "hidden_size", "eval_episodes", "learning_rate", "vae_lr", "state_decoder_std"}
    for field in dataclasses.fields(args):
        value = getattr(args, field.name)
        if field.name == "seed" or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        flag = "--" + field.name.replace("_", "-")
        if field.name in positive and not value > 0:
            return f"{flag} must be > 0, got {value}"
        if not value >= 0:  # also catches NaN
            return f"{flag} must be >= 0, got {value}"
    if not 0 < args.gamma <= 1 or not 0 <= args.gae_lambda <= 1:
        return f"--gamma must be in (0, 1] and --gae-lambda in [0, 1], got {args.gamma} and {args.gae_lambda}"
    if not 0 <= args.goal_epsilon <= 1:
        return f"--goal-epsilon must be in [0, 1], got {args.goal_epsilon}"
    batch = args.num_envs * args.num_steps
    if batch % args.num_minibatches:
        return (f"the rollout of --num-envs {args.num_envs} x --num-steps {args.num_steps} = {batch} decisions "
                f"does not divide into --num-minibatches {args.num_minibatches}")
    random_frames = min(args.random_steps // args.action_repeat, args.vae_buffer_size, args.kmeans_sample)
    if args.num_goals > random_frames:
        return (f"--num-goals {args.num_goals} is larger than the {random_frames} frames available to the first "
                f"k-means (min of --random-steps/--action-repeat, --vae-buffer-size, --kmeans-sample)")
    if args.eval_only and args.resume is None:
        return "--eval-only needs --resume PATH of a checkpoint to evaluate"
    if args.resume is not None and not os.path.isfile(args.resume):
        return f"--resume {args.resume}: no such file"
    return None


class NonFiniteError(RuntimeError):
    """NaN or inf in an observation, a loss or a gradient."""


def check_finite(value, term: str, step: int):
    finite = np.isfinite(value).all() if isinstance(value, np.ndarray) else bool(torch.isfinite(value).all())
    if not finite:
        raise NonFiniteError(f"non-finite {term} at env step {step}")


# === end shared ===


# === shared: training loop ===
# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------
def main(args: Args) -> dict:
    error = validate_args(args)
    if error is None and args.obs_type == "pixels":
        try:
            check_gl_backend()
        except GLBackendError as exc:
            error = str(exc)
    if error is not None:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    checkpoint = None
    if args.resume is not None:
        try:
            checkpoint = load_checkpoint(args.resume)
        except CheckpointError as exc:
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)

    # Run folder: runs/<run_name>/ (CleanRL layout); a resumed run keeps its folder.
    if checkpoint is not None:
        run_path = checkpoint["run_path"]
    else:
        run_name = f"{DOMAIN}-{TASK}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_path = os.path.join(args.run_dir, run_name)
    os.makedirs(run_path, exist_ok=True)
    checkpoint_path = os.path.join(run_path, "last.ckpt")

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    if args.torch_deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    rng = np.random.default_rng(args.seed)  # goal sampling, buffer sampling
    kmeans_generator = torch.Generator().manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    # --- environments -------------------------------------------------------------------------
    env_kwargs = dict(obs_type=args.obs_type, action_repeat=args.action_repeat, render_quality=args.render_quality,
                      edges=args.edges)
    envs = make_vector_env(DOMAIN, TASK, args.num_envs, args.vector_env, task_metrics, **env_kwargs)
    eval_envs = make_vector_env(DOMAIN, TASK, args.eval_episodes, "sync", task_metrics, **env_kwargs)
    obs_shape = envs.single_observation_space.shape
    action_dim = int(np.prod(envs.single_action_space.shape))
    action_low = torch.tensor(envs.single_action_space.low, device=device)
    action_high = torch.tensor(envs.single_action_space.high, device=device)

    # --- models -------------------------------------------------------------------------------
    if args.obs_type == "pixels":
        vae = PixelVAE(obs_shape[0], args.latent_dim).to(device)
    else:
        vae = StateVAE(obs_shape[0], args.latent_dim, args.state_decoder_std).to(device)
    vae_optimizer = torch.optim.Adam(vae.parameters(), lr=args.vae_lr)
    policy_input_dim = (args.latent_stack + 1) * args.latent_dim
    agent = Agent(policy_input_dim, action_dim, args.hidden_size).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)

    buffer = FrameBuffer(args.vae_buffer_size, obs_shape, np.uint8 if args.obs_type == "pixels" else np.float32)
    goal_space = GoalSpace(args.num_goals, args.latent_dim)
    competence = CompetenceTracker(args.num_goals, args.competence_window)
    novelty_memory = NoveltyMemory(args.novelty_memory, args.latent_dim, args.novelty_k)
    # Normalisers, all saved with the model so a loaded agent evaluates as it trained.
    obs_rms = RunningMeanStd(shape=obs_shape)  # state/position modes: VAE inputs
    latent_rms = RunningMeanStd(shape=(args.latent_dim,))  # policy inputs
    novelty_rms = RunningMeanStd(shape=())  # novelty scale
    distance_rms = RunningMeanStd(shape=())  # goal-distance scale
    return_rms = RunningMeanStd(shape=())  # reward scale (std of the discounted return)
    discounted_return = np.zeros(args.num_envs)

    def vae_input(obs: np.ndarray) -> torch.Tensor:
        """Pixels to [0, 1]; state vectors standardised by the running statistics."""
        x = torch.as_tensor(obs, device=device, dtype=torch.float32)
        if args.obs_type == "pixels":
            return x / 255.0
        mean = torch.as_tensor(obs_rms.mean, device=device, dtype=torch.float32)
        std = torch.as_tensor(np.sqrt(obs_rms.var + 1e-8), device=device, dtype=torch.float32)
        return ((x - mean) / std).clamp(-10, 10)

    @torch.no_grad()
    def encode(obs: np.ndarray) -> torch.Tensor:
        """mu of q(z|x), detached: PPO gradients never reach the VAE (SPEC sec. 2)."""
        return torch.cat([vae.encode(vae_input(chunk))[0] for chunk in np.array_split(obs, max(1, len(obs) // 512))])

    def normalise_latent(z: torch.Tensor) -> torch.Tensor:
        mean = torch.as_tensor(latent_rms.mean, device=device, dtype=torch.float32)
        std = torch.as_tensor(np.sqrt(latent_rms.var + 1e-8), device=device, dtype=torch.float32)
        return ((z - mean) / std).clamp(-10, 10)

    def policy_input(latent_stack: torch.Tensor, goal_latent: torch.Tensor) -> torch.Tensor:
        """[z_{t-K+1}, ..., z_t, z_goal], each standardised by the running latent statistics."""
        # Without goal conditioning the goal slot is zeros: its weights get no gradient, same as removing it,
        # and the network and its random init stay the same as the full method's.
        goal_part = normalise_latent(goal_latent) if args.goal_conditioned else torch.zeros_like(goal_latent)
        return torch.cat([normalise_latent(latent_stack).flatten(1), goal_part], dim=1)

    def vae_batch_weight(batch: torch.Tensor):
        """Per-pixel weights of the reconstruction term (--foreground-weight), or None: the thesis's loss."""
        if args.obs_type != "pixels" or args.foreground_weight == 0:
            return None
        mean_frame = torch.as_tensor(buffer.mean_obs() / 255.0, device=device, dtype=torch.float32)
        return foreground_weight(batch, mean_frame, args.foreground_weight)

    def train_vae(num_updates: int) -> tuple[float, float]:
        """Mean reconstruction loss and KL over `num_updates` updates. With 0 (a frozen VAE), the loss
        of evenly spaced buffer frames, measured without a step or a random draw, so the curves stay
        honest and a frozen run's random streams stay those of a run that measures nothing."""
        if num_updates == 0:
            batch = vae_input(buffer.obs[np.linspace(0, buffer.size - 1, args.vae_batch_size).astype(np.int64)])
            with torch.no_grad():
                _, recon, kl = vae_loss(vae, batch, args.beta, vae_batch_weight(batch), sample=False)
            return recon.item(), kl.item()
        recon_sum = kl_sum = 0.0
        for _ in range(num_updates):
            batch = vae_input(buffer.obs[buffer.sample_indices(args.vae_batch_size, rng)])
            loss, recon, kl = vae_loss(vae, batch, args.beta, vae_batch_weight(batch))
            check_finite(loss, "VAE loss", global_step)
            vae_optimizer.zero_grad()
            loss.backward()
            vae_optimizer.step()
            recon_sum, kl_sum = recon_sum + recon.item(), kl_sum + kl.item()
        return recon_sum / num_updates, kl_sum / num_updates

    def refresh_goals() -> torch.Tensor:
        """Re-encode a sample of the buffer and re-run k-means warm-started (SPEC sec. 3)."""
        idx = buffer.sample_indices(min(args.kmeans_sample, buffer.size), rng)
        latents = encode(buffer.obs[idx]).cpu()
        goal_space.refresh(latents, torch.as_tensor(buffer.task_reward[idx]), args.kmeans_iters, kmeans_generator)
        return latents

    def draw_goal_space(latents: torch.Tensor, image_dir: str):
        frames = vae_input(buffer.obs[buffer.sample_indices(8, rng)])
        log_goal_images(writer, vae, goal_space, competence, latents, frames, args, global_step, image_dir)

    def start_stack(z: torch.Tensor) -> torch.Tensor:
        return z[:, None, :].repeat(1, args.latent_stack, 1)

    # --- evaluation [4.6.3 step 7]: mean action, conditioned on the task goal -------------------
    @torch.no_grad()
    def evaluate(record_video: bool) -> dict:
        obs, _ = eval_envs.reset(seed=args.seed + 1_000_003 + global_step)
        stack = start_stack(encode(obs))
        goal = goal_space.centroids[goal_space.task_goal].to(device).expand(args.eval_episodes, -1)
        returns = np.zeros(args.eval_episodes)
        traces = [{} for _ in range(args.eval_episodes)]  # per episode: metric -> values per control step
        frames = []
        latents, targets = [], []  # per decision, for the probe of what the latent carries
        finished = np.zeros(args.eval_episodes, dtype=bool)
        while not finished.all():
            mean_action = agent.actor_mean(policy_input(stack, goal))
            action = torch.max(torch.min(mean_action, action_high), action_low)
            obs, reward, terminated, truncated, info = eval_envs.step(action.cpu().numpy())
            done = terminated | truncated
            if done.any():
                final_obs = np.stack([info["final_obs"][i] if done[i] else obs[i] for i in range(len(obs))])
            else:
                final_obs = obs
            returns += reward * ~finished
            metrics = step_metrics(info, done)
            for key, values in metrics.items():
                for i in np.flatnonzero(~finished):
                    traces[i].setdefault(key, []).extend(values[i])
            z = encode(final_obs)
            latents.append(z.cpu())
            targets.append(probe_targets(metrics))
            if record_video and not finished[0]:
                frames.append(video_frame(final_obs[0], z[0], goal[0]))
            stack = torch.cat([stack[:, 1:], z[:, None]], dim=1)
            finished |= done
        successes = [episode_success({k: np.array(v) for k, v in trace.items()}, args) for trace in traces]
        return {"episodic_return": float(returns.mean()), "success_rate": float(np.mean(successes)),
                "returns": returns.tolist(), "frames": frames,
                "probe_r2": linear_probe_r2(torch.stack(latents), np.stack(targets))}

    @torch.no_grad()
    def video_frame(obs: np.ndarray, z: torch.Tensor, goal: torch.Tensor) -> np.ndarray:
        """frame | VAE reconstruction | decoded goal, side by side (pixels); the camera in state/position modes."""
        if args.obs_type != "pixels":
            return eval_envs.unwrapped.envs[0].unwrapped.render()
        tiles = [obs[:3].transpose(1, 2, 0)]
        for latent in (z, goal):
            tiles.append((vae.decode(latent[None])[0, :3].permute(1, 2, 0).cpu().numpy() * 255).astype(np.uint8))
        return label_above(upscale(np.concatenate(tiles, axis=1), 4),
                           f"frame | VAE reconstruction | decoded goal {goal_space.task_goal} (task goal)")

    # --- state carried between rollouts (all of it goes into checkpoints) --------------------
    global_step, iteration, eval_index = 0, 0, 0
    eval_history = []
    writer_purge_step = None
    if checkpoint is not None:
        vae.load_state_dict(checkpoint["vae"])
        vae_optimizer.load_state_dict(checkpoint["vae_optimizer"])
        agent.load_state_dict(checkpoint["agent"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        buffer.load_state_dict(checkpoint["buffer"])
        goal_space.load_state_dict(checkpoint["goal_space"])
        competence.load_state_dict(checkpoint["competence"])
        novelty_memory.load_state_dict(checkpoint["novelty_memory"])
        for rms, name in [(obs_rms, "obs"), (latent_rms, "latent"), (novelty_rms, "novelty"),
                          (distance_rms, "distance"), (return_rms, "return")]:
            load_rms(rms, checkpoint["normalisers"][name])
        discounted_return = checkpoint["discounted_return"]
        global_step, iteration, eval_index = checkpoint["global_step"], checkpoint["iteration"], checkpoint["eval_index"]
        eval_history = checkpoint["eval_history"]
        # Events at the checkpoint's own step were written before it was saved: keep them.
        writer_purge_step = global_step + 1
    # An eval-only pass logs beside the run, never into the training curves it reads.
    writer = make_writer(os.path.join(run_path, "eval_only") if args.eval_only else run_path, args,
                         purge_step=None if args.eval_only else writer_purge_step)
    progress = ProgressLine(args.total_timesteps, start_step=global_step)

    def run_evaluation():
        nonlocal eval_index
        result = evaluate(args.capture_video)
        eval_index += 1
        writer.add_scalar("eval/episodic_return", result["episodic_return"], global_step)
        writer.add_scalar("eval/success_rate", result["success_rate"], global_step)
        # The latent's probe on the agent's own evaluation episodes: all of an episode, not a rollout's quarter.
        writer.add_scalar("eval/probe_r2", result["probe_r2"], global_step)
        writer.add_scalar("eval/task_goal", goal_space.task_goal, global_step)
        eval_history.append({"step": global_step, "episodic_return": result["episodic_return"],
                             "success_rate": result["success_rate"], "returns": result["returns"],
                             "probe_r2": result["probe_r2"],
                             "task_goal": goal_space.task_goal})
        progress.set_eval(result["episodic_return"], result["success_rate"])
        if result["frames"]:
            path = write_mp4(os.path.join(run_path, "videos", f"eval_{global_step:08d}.mp4"), result["frames"])
            writer.add_text("eval/video", path, global_step)

    if args.eval_only:
        # The goal-space pictures of the loaded checkpoint, then one evaluation (its video with --capture-video).
        idx = buffer.sample_indices(min(args.kmeans_sample, buffer.size), rng)
        draw_goal_space(encode(buffer.obs[idx]).cpu(), os.path.join(run_path, "eval_only", "images"))
        run_evaluation()
        print(json.dumps(eval_history[-1]), flush=True)
        writer.close()
        envs.close()
        eval_envs.close()
        return eval_history[-1]

    # --- random exploration phase [Table 4.5] and VAE warm-up ---------------------------------
    if checkpoint is None:
        obs, _ = envs.reset(seed=args.seed)
        envs.action_space.seed(args.seed)
        while global_step < args.random_steps:
            obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
            done = terminated | truncated
            real_next_obs = np.stack([info["final_obs"][i] if done[i] else obs[i] for i in range(len(obs))])
            check_finite(real_next_obs, "observation", global_step)
            if args.obs_type != "pixels":
                obs_rms.update(real_next_obs)
            buffer.add(real_next_obs, reward)
            global_step += args.num_envs * args.action_repeat
            log_episodes(writer, info, global_step)
        print(f"random phase: {buffer.size} frames; training the VAE for {args.vae_warmup_updates} updates", flush=True)
        recon, kl = train_vae(args.vae_warmup_updates)
        writer.add_scalar("vae/recon_loss", recon, global_step)
        writer.add_scalar("vae/kl", kl, global_step)
        draw_goal_space(refresh_goals(), os.path.join(run_path, "images"))
        last_refresh_step = global_step
        z = encode(obs)
        latent_rms.update(z.cpu().numpy())
        latent_stack = start_stack(z)
        goals = competence.sample_goals(args.num_envs, args.goal_epsilon, rng)
        goal_steps = np.zeros(args.num_envs, dtype=np.int64)
        goal_reached = np.zeros(args.num_envs, dtype=bool)
        next_checkpoint_step = global_step + args.checkpoint_every if args.checkpoint_every else None
        next_eval_step = global_step + args.eval_every if args.eval_every else None
    else:
        carry = checkpoint["carry"]
        restore_env_snapshots(envs, carry["env_snapshots"])
        envs.episode_returns, envs.episode_lengths = carry["episode_returns"], carry["episode_lengths"]
        obs, latent_stack, goals, goal_steps = carry["obs"], carry["latent_stack"].to(device), carry["goals"], carry["goal_steps"]
        goal_reached = carry.get("goal_reached", np.zeros(args.num_envs, dtype=bool))  # absent: an older checkpoint
        last_refresh_step, next_checkpoint_step, next_eval_step = (
            carry["last_refresh_step"], carry["next_checkpoint_step"], carry["next_eval_step"])
        random.setstate(carry["python_rng"])
        np.random.set_state(carry["numpy_global_rng"])
        rng.bit_generator.state = carry["numpy_rng"]
        torch.set_rng_state(carry["torch_rng"])
        kmeans_generator.set_state(carry["kmeans_rng"])
        envs.action_space.seed(args.seed)
        print(f"resumed from {args.resume} at env step {global_step:,}", flush=True)

    def save(path: str) -> int:
        state = {
            "args": dataclasses.asdict(args), "run_path": run_path,
            "global_step": global_step, "iteration": iteration, "eval_index": eval_index, "eval_history": eval_history,
            "vae": vae.state_dict(), "vae_optimizer": vae_optimizer.state_dict(),
            "agent": agent.state_dict(), "optimizer": optimizer.state_dict(),
            "buffer": buffer.state_dict(), "goal_space": goal_space.state_dict(),
            "competence": competence.state_dict(), "novelty_memory": novelty_memory.state_dict(),
            "normalisers": {name: rms_state(rms) for name, rms in [
                ("obs", obs_rms), ("latent", latent_rms), ("novelty", novelty_rms),
                ("distance", distance_rms), ("return", return_rms)]},
            "discounted_return": discounted_return,
            "carry": {
                "env_snapshots": env_snapshots(envs),
                "episode_returns": envs.episode_returns, "episode_lengths": envs.episode_lengths,
                "obs": obs, "latent_stack": latent_stack.cpu(), "goals": goals, "goal_steps": goal_steps,
                "goal_reached": goal_reached,
                "last_refresh_step": last_refresh_step, "next_checkpoint_step": next_checkpoint_step,
                "next_eval_step": next_eval_step,
                "python_rng": random.getstate(), "numpy_global_rng": np.random.get_state(),
                "numpy_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "kmeans_rng": kmeans_generator.get_state(),
            },
        }
        return save_checkpoint(state, path)

    # Ctrl-C / SIGTERM: finish the current iteration, save, exit (a second Ctrl-C stops at once).
    stop_requested = []

    def request_stop(signum, frame):
        if stop_requested:
            raise KeyboardInterrupt
        stop_requested.append(signum)
        print(f"\nsignal {signum}: saving a checkpoint at the end of this iteration", flush=True)

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)

    progress_time = [time.time()]

    # --- rollout storage ----------------------------------------------------------------------
    T, N = args.num_steps, args.num_envs
    inputs = torch.zeros((T, N, policy_input_dim), device=device)
    actions = torch.zeros((T, N, action_dim), device=device)
    logprobs = torch.zeros((T, N), device=device)
    values = torch.zeros((T, N), device=device)
    next_latents = torch.zeros((T, N, args.latent_dim), device=device)
    step_goals = np.zeros((T, N), dtype=np.int64)
    step_lp = np.zeros((T, N), dtype=np.float32)
    task_rewards = np.zeros((T, N), dtype=np.float32)
    step_probe_targets = None  # (T, N, targets), sized on the first step
    dones = np.zeros((T, N), dtype=bool)
    truncations = np.zeros((T, N), dtype=bool)
    final_inputs = {}  # (t, i) -> policy input of the last state of an episode cut at the time limit
    batch_size = T * N
    minibatch_size = batch_size // args.num_minibatches
    num_iterations_total = max(1, (args.total_timesteps - args.random_steps) // (batch_size * args.action_repeat))
    # Where the loop's time goes (time/<phase> in TensorBoard, benchmarks/throughput.py's table).
    timer = PhaseTimer()
    loop_start_time, loop_start_step = time.perf_counter(), global_step

    # --- the main loop: rollout -> intrinsic reward -> GAE -> PPO update -> VAE -> goals -> eval --
    while global_step < args.total_timesteps and not stop_requested:
        iteration += 1
        if args.anneal_lr:
            frac = max(0.0, 1.0 - (iteration - 1.0) / num_iterations_total)
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        centroids = goal_space.centroids.to(device)
        radius = goal_space.radius.to(device)
        attempts = reached_count = 0
        final_inputs.clear()
        rollout_start = time.time()

        for t in range(T):
            global_step += N * args.action_repeat
            with timer("policy"), torch.no_grad():
                x = policy_input(latent_stack, centroids[goals])
                action, logprob, _, value = agent.get_action_and_value(x)
            inputs[t], actions[t], logprobs[t], values[t] = x, action, logprob, value.flatten()
            step_goals[t] = goals
            step_lp[t] = competence.all_lp()[goals]

            with timer("env"):
                obs, reward, terminated, truncated, info = envs.step(action.cpu().numpy())
            done = terminated | truncated
            real_next_obs = np.stack([info["final_obs"][i] if done[i] else obs[i] for i in range(N)]) if done.any() else obs
            check_finite(real_next_obs, "observation", global_step)
            if args.obs_type != "pixels":
                obs_rms.update(real_next_obs)
            buffer.add(real_next_obs, reward)
            # One batched encode: the frames the actions led to, plus first frames of new episodes.
            with timer("encode"):
                z_all = encode(np.concatenate([real_next_obs, obs[done]]) if done.any() else real_next_obs)
            z_next = z_all[:N]
            next_latents[t], task_rewards[t], dones[t], truncations[t] = z_next, reward, done, truncated & ~terminated
            targets = probe_targets(step_metrics(info, done))
            if step_probe_targets is None:
                step_probe_targets = np.zeros((T, *targets.shape), dtype=np.float32)
            step_probe_targets[t] = targets

            # Goal attempts [4.3.3, SPEC 4-5]: success when z' enters the goal's radius within the horizon; the
            # next goal is picked at the horizon or the episode's end (or, --end-attempt-on-reach, on reaching).
            reached = ((z_next - centroids[goals]).norm(dim=1) <= radius[goals]).cpu().numpy()
            goal_steps += 1
            new_stack = torch.cat([latent_stack[:, 1:], z_next[:, None]], dim=1)
            for i in np.flatnonzero(truncations[t]):
                final_inputs[(t, i)] = policy_input(new_stack[i : i + 1], centroids[goals[i : i + 1]])
            first_reach = reached & ~goal_reached
            goal_reached |= reached
            attempt_over = (goal_steps >= args.goal_horizon) | done
            if args.end_attempt_on_reach:
                attempt_over |= reached
            for i in np.flatnonzero(attempt_over):
                competence.record(int(goals[i]), bool(goal_reached[i]))
            attempts, reached_count = attempts + int(attempt_over.sum()), reached_count + int(first_reach.sum())
            if attempt_over.any():
                goals[attempt_over] = competence.sample_goals(int(attempt_over.sum()), args.goal_epsilon, rng)
                goal_steps[attempt_over] = 0
                goal_reached[attempt_over] = False
            if done.any():
                new_stack[done] = start_stack(z_all[N:])
            latent_stack = new_stack
            log_episodes(writer, info, global_step)

        # --- intrinsic reward, eq. 4.9, computed once per rollout in batch ----------------------
        z_flat = next_latents.reshape(-1, args.latent_dim)
        with timer("novelty"):
            novelty = novelty_memory.novelty(z_flat.cpu()).numpy().reshape(T, N)
            novelty_memory.add(z_flat.cpu())
        goal_distance = (next_latents - centroids[torch.as_tensor(step_goals, device=device)]).norm(dim=2).cpu().numpy()
        novelty_rms.update(novelty.ravel())
        distance_rms.update(goal_distance.ravel())
        novelty_term = novelty / (novelty_rms.mean + 1e-8)
        goal_term = -goal_distance / (distance_rms.mean + 1e-8)
        total_reward = (args.w1 * args.alpha * novelty_term + args.w2 * args.beta_lp * step_lp
                        + args.w_goal * goal_term + args.extrinsic_coef * task_rewards)
        check_finite(total_reward, "reward", global_step)
        # Reward scale: running std of the discounted return (CleanRL's NormalizeReward, in batch).
        returns_seen = np.zeros((T, N))
        for t in range(T):
            discounted_return = discounted_return * args.gamma + total_reward[t]
            returns_seen[t] = discounted_return
            discounted_return = discounted_return * ~dones[t]
        return_rms.update(returns_seen.ravel())
        rewards = torch.as_tensor(total_reward / np.sqrt(return_rms.var + 1e-8), dtype=torch.float32, device=device)
        latent_rms.update(z_flat.cpu().numpy())

        # --- GAE; a time-limit cut bootstraps from V(last state), it is not an end -------------
        with timer("ppo_update"), torch.no_grad():
            for (t, i), x_final in final_inputs.items():
                rewards[t, i] += args.gamma * agent.get_value(x_final).item()
            next_value = agent.get_value(policy_input(latent_stack, centroids[goals])).flatten()
            advantages = torch.zeros_like(rewards)
            last_gae = 0
            not_done = torch.as_tensor(~dones, dtype=torch.float32, device=device)
            for t in reversed(range(T)):
                following_value = next_value if t == T - 1 else values[t + 1]
                delta = rewards[t] + args.gamma * following_value * not_done[t] - values[t]
                last_gae = delta + args.gamma * args.gae_lambda * not_done[t] * last_gae
                advantages[t] = last_gae
            returns = advantages + values

        # --- clipped PPO update [2.6] -----------------------------------------------------------
        with timer("ppo_update"):
            b_inputs, b_actions = inputs.reshape(batch_size, -1), actions.reshape(batch_size, -1)
            b_logprobs, b_advantages = logprobs.reshape(-1), advantages.reshape(-1)
            b_returns, b_values = returns.reshape(-1), values.reshape(-1)
            clipfracs = []
            for epoch in range(args.update_epochs):
                order = torch.randperm(batch_size, device=device)
                for start in range(0, batch_size, minibatch_size):
                    mb = order[start : start + minibatch_size]
                    _, new_logprob, entropy, new_value = agent.get_action_and_value(b_inputs[mb], b_actions[mb])
                    log_ratio = new_logprob - b_logprobs[mb]
                    ratio = log_ratio.exp()
                    with torch.no_grad():
                        approx_kl = ((ratio - 1) - log_ratio).mean()
                        clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
                    mb_adv = b_advantages[mb]
                    if args.norm_adv:
                        mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                    pg_loss = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
                    new_value = new_value.flatten()
                    if args.clip_vloss:
                        v_clipped = b_values[mb] + (new_value - b_values[mb]).clamp(-args.clip_coef, args.clip_coef)
                        v_loss = 0.5 * torch.max((new_value - b_returns[mb]) ** 2, (v_clipped - b_returns[mb]) ** 2).mean()
                    else:
                        v_loss = 0.5 * ((new_value - b_returns[mb]) ** 2).mean()
                    entropy_loss = entropy.mean()
                    loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef
                    check_finite(loss, "PPO loss", global_step)
                    optimizer.zero_grad()
                    loss.backward()
                    grad_norm = nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    check_finite(grad_norm, "PPO gradient", global_step)
                    optimizer.step()

        # --- VAE keeps learning online from the frame buffer [4.1.2], until --vae-freeze-step ----
        # Each VAE step moves every latent the policy and value read; frozen, they are fixed inputs.
        vae_frozen = 0 < args.vae_freeze_step <= global_step
        with timer("vae_update"):
            recon, kl = train_vae(0 if vae_frozen else args.vae_updates_per_rollout)
        if global_step - last_refresh_step >= args.goal_refresh_every:
            with timer("goal_refresh"):
                draw_goal_space(refresh_goals(), os.path.join(run_path, "images"))
            last_refresh_step = global_step

        # --- logging (CleanRL's keys first) ----------------------------------------------------
        with timer("logging"):
            y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
            var_y = np.var(y_true)
            explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
            sps = progress.steps_per_second(global_step)
            scalars = {
                "charts/learning_rate": optimizer.param_groups[0]["lr"], "charts/SPS": sps,
                "losses/value_loss": v_loss.item(), "losses/policy_loss": pg_loss.item(),
                "losses/entropy": entropy_loss.item(), "losses/approx_kl": approx_kl.item(),
                "losses/clipfrac": float(np.mean(clipfracs)), "losses/explained_variance": explained_var,
                "vae/recon_loss": recon, "vae/kl": kl,
                "vae/probe_r2": linear_probe_r2(next_latents.cpu(), step_probe_targets),
                "intrinsic/novelty": float(novelty_term.mean()), "intrinsic/learning_progress": float(step_lp.mean()),
                "intrinsic/goal_term": float(goal_term.mean()),
                "reward/extrinsic": float(task_rewards.mean()), "reward/total": float(total_reward.mean()),
                "goals/competence_mean": float(competence.all_competence().mean()),
                "goals/lp_mean": float(competence.all_lp().mean()),
                "goals/reach_rate": reached_count / max(attempts, 1), "goals/task_goal": goal_space.task_goal,
            }
            loop_seconds = time.perf_counter() - loop_start_time
            scalars.update({f"time/{phase}": share for phase, share in timer.shares(loop_seconds).items()})
            for key, value in scalars.items():
                writer.add_scalar(key, value, global_step)

        # --- evaluation ------------------------------------------------------------------------
        if next_eval_step is not None and global_step >= next_eval_step:
            with timer("eval"):
                run_evaluation()
            next_eval_step += args.eval_every
        if next_checkpoint_step is not None and global_step >= next_checkpoint_step:
            with timer("checkpoint"):
                save(checkpoint_path)
            next_checkpoint_step += args.checkpoint_every
        if time.time() - progress_time[0] > 5 or global_step >= args.total_timesteps:
            progress.update(global_step)
            progress_time[0] = time.time()

    # --- end of training ------------------------------------------------------------------------
    loop_seconds = time.perf_counter() - loop_start_time
    interrupted = bool(stop_requested)
    if not interrupted and (not eval_history or eval_history[-1]["step"] != global_step):
        run_evaluation()
    if interrupted or args.checkpoint_every:
        size = save(checkpoint_path)
        print(f"checkpoint: {checkpoint_path} ({size / 1e6:.1f} MB)", flush=True)
    if args.save_model and not interrupted:
        save(os.path.join(run_path, "final.ckpt"))
    summary = summarise(eval_history, global_step, progress)
    # The loop after the random phase and VAE warm-up, with its time per phase (the benchmark's).
    summary["loop"] = {"steps": global_step - loop_start_step, "seconds": round(loop_seconds, 3),
                       "phase_seconds": {phase: round(sec, 3) for phase, sec in timer.seconds.items()}}
    with open(os.path.join(run_path, "eval_history.json"), "w") as f:
        json.dump({"args": dataclasses.asdict(args), "evals": eval_history, "summary": summary}, f, indent=1)
    writer.close()
    envs.close()
    eval_envs.close()
    print(json.dumps(summary), flush=True)
    if interrupted:
        sys.exit(130)
    return summary


def linear_probe_r2(latents: torch.Tensor, targets: np.ndarray, block: int = 16) -> float:
    """How much of the task state a linear map from mu recovers (SPEC "known risks"): latents
    (T, N, d) and targets (T, N, m) of one rollout or evaluation. A ridge fit on alternate blocks of
    `block` decisions of every env, R^2 on the blocks between, averaged over target dims. Blocks,
    not single steps: neighbouring frames are near copies, so a random split would flatter the probe;
    and not one env against another: a rollout shows each env only a quarter of an episode."""
    block = max(1, min(block, latents.shape[0] // 2))
    x = torch.cat([latents.double(), torch.ones(*latents.shape[:2], 1, dtype=torch.float64)], dim=2)
    y = torch.as_tensor(targets, dtype=torch.float64)
    fit_rows = (torch.arange(x.shape[0]) // block) % 2 == 0
    x_fit, y_fit = x[fit_rows].reshape(-1, x.shape[2]), y[fit_rows].reshape(-1, y.shape[2])
    x_test, y_test = x[~fit_rows].reshape(-1, x.shape[2]), y[~fit_rows].reshape(-1, y.shape[2])
    gram = x_fit.T @ x_fit
    ridge = 1e-3 * gram.diagonal().mean() * torch.eye(x.shape[2], dtype=torch.float64)
    weights = torch.linalg.solve(gram + ridge, x_fit.T @ y_fit)
    residual = ((y_test - x_test @ weights) ** 2).sum(0)
    total = ((y_test - y_test.mean(0)) ** 2).sum(0).clamp_min(1e-12)
    return float((1 - residual / total).mean())


def summarise(eval_history: list, global_step: int, progress: ProgressLine) -> dict:
    """Final eval return and success, and learning speed: the first env step at which the eval
    return reached 50% / 90% of its final value [4.6.4 sample efficiency, learning speed]."""
    summary = {"global_step": global_step, "mean_sps": round(progress.steps_per_second(global_step), 1)}
    if eval_history:
        final = eval_history[-1]["episodic_return"]
        summary.update(final_return=final, final_success_rate=eval_history[-1]["success_rate"])
        for fraction in (0.5, 0.9):
            hit = [e["step"] for e in eval_history if final > 0 and e["episodic_return"] >= fraction * final]
            summary[f"steps_to_{int(fraction * 100)}pct"] = hit[0] if hit else None
    return summary


@torch.no_grad()
def log_goal_images(writer, vae, goal_space: GoalSpace, competence: CompetenceTracker, latents: torch.Tensor,
                    frames: torch.Tensor, args: Args, step: int, image_dir: str):
    """The goal space at a refresh, in TensorBoard and as PNGs in `image_dir` [4.2]:
    input frames over their reconstructions; each goal centroid decoded, with its competence C and
    learning progress LP (eq. 4.5), the task goal outlined; a PCA map of the latent sample coloured
    by nearest goal, the task goal ringed. The first two need pixels; the map is drawn for both."""
    device = next(vae.parameters()).device
    task_goal = goal_space.task_goal
    pictures = {}
    if args.obs_type == "pixels":
        def to_rgb(x):
            return (x[:, :3].permute(0, 2, 3, 1).cpu().numpy() * 255).astype(np.uint8)

        recon = vae.decode(vae.encode(frames)[0])
        tiles = [upscale(tile, 2) for tile in np.concatenate([to_rgb(frames), to_rgb(recon)])]
        pictures["vae/reconstructions"] = label_above(grid(tiles, len(frames)),
                                                      f"step {step:,}: frames (top), VAE reconstructions (bottom)")
        c, lp = competence.all_competence(), competence.all_lp()
        tiles = [label_below(upscale(tile, 2), [f"goal {j}" + (" task" if j == task_goal else ""),
                                                f"C {c[j]:.2f} LP {lp[j]:.2f}"],
                             outline=YELLOW if j == task_goal else None)
                 for j, tile in enumerate(to_rgb(vae.decode(goal_space.centroids.to(device))))]
        pictures["goals/decoded_centroids"] = label_above(grid(tiles, int(np.ceil(np.sqrt(len(tiles))))),
                                                          f"step {step:,}: decoded goals")
    # PCA with torch: the 2 directions of largest variance of the latent sample.
    mean = latents.mean(0)
    _, singular_values, v = torch.linalg.svd(latents - mean, full_matrices=False)
    explained = float((singular_values[:2] ** 2).sum() / (singular_values**2).sum().clamp_min(1e-12))
    labels = torch.cdist(latents, goal_space.centroids).argmin(1)
    pictures["goals/latent_map"] = scatter_map(
        ((latents - mean) @ v[:2].T).numpy(), labels.numpy(), ((goal_space.centroids - mean) @ v[:2].T).numpy(),
        task_goal, title=f"step {step:,}: latent PCA ({100 * explained:.0f}% var), ring: task goal {task_goal}")
    for tag, image in pictures.items():
        writer.add_image(tag, image, step, dataformats="HWC")
        save_png(os.path.join(image_dir, f"{tag.split('/')[1]}_{step:08d}.png"), image)


def log_episodes(writer, info: dict, global_step: int):
    """charts/episodic_return and _length from gymnasium's RecordEpisodeStatistics."""
    if "episode" in info:
        for i in np.flatnonzero(info["_episode"]):
            writer.add_scalar("charts/episodic_return", info["episode"]["r"][i], global_step)
            writer.add_scalar("charts/episodic_length", info["episode"]["l"][i], global_step)


# === end shared ===


if __name__ == "__main__":
    try:
        main(tyro.cli(Args))
    except NonFiniteError as exc:
        # Checkpoints are written only after these checks pass, so the last one on disk is good.
        print(f"error: {exc}; stopped, the last good checkpoint is kept", file=sys.stderr)
        sys.exit(3)
