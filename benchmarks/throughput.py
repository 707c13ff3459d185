"""Throughput of a GSF-PPO script against its environment alone, measured in one run.

    python benchmarks/throughput.py --script gsf_ppo_cartpole.py --obs-type pixels --decisions 10240

Each repeat times, in this process and back to back:
  (a) env only: the script's vector env (same kind, count, render quality, action repeat) stepped
      with uniform random actions, including the same final-observation handling, for N decisions;
  (b) training: the script's own main() for N decisions after a short random phase and VAE
      warm-up (their length does not change the cost of a loop iteration), with evaluation and
      periodic checkpoints off; its time per phase comes from the loop's own PhaseTimer.
A decision is one action of one env (action repeat control steps, one frame). The machine is
shared and noisy, so the ratio (b)/(a) is taken within a repeat and the median over repeats is
the result. The last line is `ratio <median>`.

With --memory, a child process builds the script's default frame buffer (a 1M-step run fills
it completely), fills it, and measures the peak resident memory of holding it and of writing
it into a checkpoint, which is the peak of a long run.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


@dataclass
class Args:
    script: str = "gsf_ppo_cartpole.py"
    """the GSF-PPO script to measure"""
    obs_type: str = "pixels"
    """pixels or state"""
    decisions: int = 10240
    """decisions (env actions, all envs together) timed per measurement; rounded up to whole rollouts"""
    repeats: int = 3
    """env-only / training pairs; the median ratio is reported"""
    random_steps: int = 2000
    """env steps of the training run's random phase (the script's default is 10000)"""
    vae_warmup_updates: int = 20
    """VAE warm-up updates of the training run (the script's default is 1000)"""
    env_only: bool = False
    """time only the env (e.g. to compare --script-flags='--render-quality full')"""
    memory: bool = False
    """also measure peak resident memory with the default frame buffer full"""
    script_flags: str = ""
    """extra flags for the script as one quoted string, with =: --script-flags='--num-envs 8'"""


def load_script(path: str):
    path = os.path.join(ROOT, path) if not os.path.isabs(path) else path
    if not os.path.isfile(path):
        sys.exit(f"error: --script {path}: no such file")
    spec = importlib.util.spec_from_file_location(os.path.splitext(os.path.basename(path))[0], path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # env workers (spawn) import the task's metrics function by this name
    spec.loader.exec_module(module)
    return module


def script_args(module, bench: Args, run_dir: str):
    """The script's defaults, the user's extra flags, then what the benchmark must fix."""
    args = tyro.cli(module.Args, args=shlex.split(bench.script_flags))
    rollout = args.num_envs * args.num_steps
    iterations = -(-bench.decisions // rollout)
    return dataclasses.replace(
        args, obs_type=bench.obs_type, random_steps=bench.random_steps, vae_warmup_updates=bench.vae_warmup_updates,
        total_timesteps=bench.random_steps + iterations * rollout * args.action_repeat,
        eval_every=0, eval_episodes=1, checkpoint_every=0, capture_video=False, run_dir=run_dir,
        exp_name="throughput")


def env_only(module, args, decisions: int) -> tuple[float, list]:
    """Decisions per second of the vector env with random actions, and each worker's RSS (MB)."""
    from common.envs import make_vector_env

    envs = make_vector_env(module.DOMAIN, module.TASK, args.num_envs, args.vector_env, module.task_metrics,
                           obs_type=args.obs_type, action_repeat=args.action_repeat,
                           render_quality=args.render_quality, edges=args.edges)
    envs.reset(seed=args.seed)
    envs.action_space.seed(args.seed)
    for _ in range(10):  # let the workers settle (first renders build GL state)
        envs.step(envs.action_space.sample())
    steps = -(-decisions // args.num_envs)
    start = time.perf_counter()
    for _ in range(steps):
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        done = terminated | truncated
        if done.any():
            obs = np.stack([info["final_obs"][i] if done[i] else obs[i] for i in range(len(obs))])
    seconds = time.perf_counter() - start
    worker_rss_mb = [rss_mb(p.pid) for p in getattr(envs.unwrapped, "processes", [])]
    envs.close()
    return steps * args.num_envs / seconds, worker_rss_mb


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmRSS"))


def training(module, args) -> tuple[float, dict]:
    """Decisions per second of the training loop after warm-up, and its seconds per phase."""
    summary = module.main(args)
    loop = summary["loop"]
    decisions = loop["steps"] / args.action_repeat
    return decisions / loop["seconds"], loop


def memory_report(bench: Args) -> dict:
    """Peak RSS (MB) of a child that holds the script's default frame buffer full, then checkpoints it."""
    code = f"""
import json, os, resource, sys, tempfile
import numpy as np, torch
sys.path.insert(0, {ROOT!r})
import importlib.util
spec = importlib.util.spec_from_file_location("script", {os.path.join(ROOT, bench.script)!r})
m = importlib.util.module_from_spec(spec); sys.modules["script"] = m; spec.loader.exec_module(m)
from common.checkpoint import save_checkpoint
import tyro
args = tyro.cli(m.Args, args={shlex.split(bench.script_flags)!r})
from common.envs import DMCEnv
space = DMCEnv(m.DOMAIN, m.TASK, obs_type={bench.obs_type!r}, edges=args.edges).observation_space
shape, dtype = space.shape, space.dtype
peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
base = peak()
buffer = m.FrameBuffer(args.vae_buffer_size, shape, dtype)
rng = np.random.default_rng(0)
for start in range(0, args.vae_buffer_size, 4096):
    n = min(4096, args.vae_buffer_size - start)
    buffer.add(rng.integers(0, 255, (n, *shape)).astype(dtype), np.zeros(n))
full = peak()
with tempfile.TemporaryDirectory() as d:
    size = save_checkpoint({{"buffer": buffer.state_dict()}}, os.path.join(d, "c.ckpt"))
print(json.dumps({{"frames": args.vae_buffer_size, "buffer_mb": buffer.obs.nbytes / 2**20,
                   "rss_before_mb": base, "rss_buffer_full_mb": full, "rss_peak_checkpoint_mb": peak(),
                   "checkpoint_mb": size / 2**20}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def print_memory(bench: Args):
    mem = memory_report(bench)
    print(f"frame buffer of {mem['frames']:,} frames ({mem['buffer_mb']:.0f} MB): peak RSS "
          f"{mem['rss_buffer_full_mb']:.0f} MB full, {mem['rss_peak_checkpoint_mb']:.0f} MB while writing a "
          f"{mem['checkpoint_mb']:.0f} MB checkpoint (no env workers or models in this measurement)")


def main(bench: Args):
    module = load_script(bench.script)
    ratios, env_rates, train_rates, loops = [], [], [], []
    with tempfile.TemporaryDirectory() as run_dir:
        args = script_args(module, bench, run_dir)
        print(f"{bench.script} {bench.obs_type}: {args.num_envs} {args.vector_env} envs, "
              f"render {args.render_quality}, torch threads {args.torch_threads or 'default'}", flush=True)
        for repeat in range(bench.repeats):
            env_rate, worker_rss = env_only(module, args, bench.decisions)
            if bench.env_only:
                env_rates.append(env_rate)
                print(f"repeat {repeat + 1}: env only {env_rate:7.1f} decisions/s", flush=True)
                continue
            train_rate, loop = training(module, args)
            env_rates.append(env_rate)
            train_rates.append(train_rate)
            loops.append(loop)
            ratios.append(train_rate / env_rate)
            print(f"repeat {repeat + 1}: env only {env_rate:7.1f} decisions/s | training {train_rate:7.1f} "
                  f"decisions/s | ratio {train_rate / env_rate:.3f}", flush=True)

    if bench.env_only:
        print(f"env only {np.median(env_rates):.1f} decisions/s")
        if bench.memory:
            print_memory(bench)
        return
    # Where the training loop's time goes, summed over repeats.
    total = sum(loop["seconds"] for loop in loops)
    phases = {}
    for loop in loops:
        for phase, seconds in loop["phase_seconds"].items():
            phases[phase] = phases.get(phase, 0.0) + seconds
    phases["other (bookkeeping, buffer, rewards)"] = total - sum(phases.values())
    decisions = sum(loop["steps"] for loop in loops) / args.action_repeat
    print("\nphase                                  share   ms/decision")
    for phase, seconds in sorted(phases.items(), key=lambda kv: -kv[1]):
        print(f"{phase:<38} {100 * seconds / total:5.1f}%   {1000 * seconds / decisions:8.3f}")
    print(f"{'total':<38} 100.0%   {1000 * total / decisions:8.3f}")
    print(f"\nenv only  {np.median(env_rates):.1f} decisions/s ({args.action_repeat * np.median(env_rates):.0f} env steps/s)")
    print(f"training  {np.median(train_rates):.1f} decisions/s ({args.action_repeat * np.median(train_rates):.0f} env steps/s)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if worker_rss:
        print(f"env workers: {len(worker_rss)} processes of {np.mean(worker_rss):.0f} MB resident each")
    print(f"peak RSS of this process {peak:.0f} MB (frame buffer filled only {args.random_steps // args.action_repeat + int(decisions / bench.repeats)} frames)")
    if bench.memory:
        print_memory(bench)
    print(f"ratio {np.median(ratios):.2f}")


if __name__ == "__main__":
    main(tyro.cli(Args))
