"""Did my change break the script? Rerun it under recorded flags and seeds and compare.

    python benchmarks/regress.py gsf_ppo_cartpole.py --tier smoke          # ~1 min, state obs
    python benchmarks/regress.py gsf_ppo_cartpole.py --tier full           # 1M pixel steps per seed
    python benchmarks/regress.py gsf_ppo_cartpole.py --tier smoke --write  # record anew (after a deliberate change)

Records live in benchmarks/recorded/<script>.<tier>.json: the flags, seeds, commit, package
versions, machine, and the eval return and success rate at every eval point of every seed.

The rule, and why:
  * Same platform (same CPU model and SIMD path, Python, torch, NumPy, MuJoCo, dm_control, gymnasium) and a
    bit-reproducible configuration (one torch thread, deterministic torch): a run is a
    pure function of its seed, so every eval return must be equal to the recorded one, to the
    last bit. Anything else is a behaviour change, and a smoke run is too short for a tolerance
    to tell a bug from noise; equality is the only rule that can.
  * Otherwise floating-point results drift (other SIMD paths, other library versions) and only
    the statistics can be compared: the score of a seed is its mean eval return over the last
    third of the eval points; across the recorded seeds the score has mean m and std s; the
    rerun regresses when the mean score of its seeds is below m - 2 s / sqrt(n_rerun) - 2 s,
    i.e. outside what seed-to-seed spread explains (std floored at 5% of |m| + 1 so that
    identical recorded seeds do not make a zero-width band).
Exit status: 0 pass, 1 regression, 2 bad usage or no record.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RECORDED = os.path.join(ROOT, "benchmarks", "recorded")

# The flags of each tier on top of the script's defaults (the seed is added per run).
TIER_FLAGS = {
    # Seconds per seed: state obs, sync envs, one torch thread, every phase of the loop exercised.
    "smoke": ["--obs-type", "state", "--vector-env", "sync", "--torch-threads", "1", "--total-timesteps", "6000",
              "--random-steps", "1000", "--vae-warmup-updates", "20", "--num-envs", "2", "--num-steps", "128",
              "--num-minibatches", "4", "--update-epochs", "4", "--eval-every", "2000", "--eval-episodes", "2",
              "--goal-refresh-every", "2000", "--num-goals", "8", "--kmeans-sample", "512", "--checkpoint-every", "0"],
    # The recorded returns of the README: 1M env steps from pixels, the script's defaults (two torch
    # threads on this machine, so the tolerance rule applies even on the recorded platform).
    "full": ["--checkpoint-every", "100000"],
}
TIER_SEEDS = {"smoke": [1, 2, 3], "full": [1]}
# Training curves at the last iteration, compared under the exact rule too: a short hopper run
# scores 0 at every eval, so its returns alone would not notice a broken update.
FINAL_SCALARS = ["losses/value_loss", "losses/policy_loss", "losses/entropy", "vae/recon_loss", "vae/kl",
                 "reward/total", "goals/task_goal"]
# What makes torch, MKL, oneDNN and NumPy take a narrower SIMD path than the CPU offers. On an AVX-512 machine,
# ONEDNN_MAX_CPU_ISA=AVX2 (the convolutions) and NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR" (the
# reward's exp) rerun a record made on an AVX2 one to the last bit; ATEN_CPU_CAPABILITY and MKL_ENABLE_INSTRUCTIONS
# changed nothing measured (README, "Why a record does not reproduce"). MKL also picks its kernels by CPU vendor:
# a preloaded library (benchmarks/mkl_intel_path.c) puts an AMD machine on MKL's Intel path, and with it a record
# made on an Intel Xeon reruns to the last bit, so LD_PRELOAD is part of the path too.
SIMD_OVERRIDES = ("ATEN_CPU_CAPABILITY", "MKL_ENABLE_INSTRUCTIONS", "ONEDNN_MAX_CPU_ISA", "NPY_DISABLE_CPU_FEATURES",
                  "LD_PRELOAD")


@dataclass
class Args:
    script: tyro.conf.Positional[str]
    """the script to check, e.g. gsf_ppo_cartpole.py (a copy elsewhere is fine with --record)"""
    tier: str = "smoke"
    """smoke (seconds, state obs, run by the tests) or full (1M pixel steps per seed)"""
    seeds: Optional[list[int]] = None
    """rerun only these of the recorded seeds (default: all of them)"""
    record: Optional[str] = None
    """the record to compare with (default: benchmarks/recorded/<script>.<tier>.json)"""
    write: bool = False
    """run the tier's seeds and write the record instead of comparing"""
    run_dir: Optional[str] = None
    """keep the reruns' run folders here (default: a temporary folder)"""


def platform_fingerprint() -> dict:
    import importlib.metadata as metadata

    cpu = "unknown"
    if os.path.isfile("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    versions = {name: metadata.version(name) for name in ("torch", "numpy", "mujoco", "dm_control", "gymnasium")}
    import torch

    # One CPU model name can cover machines with and without AVX-512 ("AMD EPYC" does), and torch, MKL and
    # oneDNN pick their kernels by what the CPU has, so the float path, and a run, differs between them
    # (README, "Why a record does not reproduce"). The variables that force a narrower path are part of it too.
    simd = {"simd": torch.backends.cpu.get_cpu_capability()}
    forced = {name: os.environ[name] for name in SIMD_OVERRIDES if os.environ.get(name)}
    if forced:
        simd["simd_overrides"] = forced
    return {"cpu": cpu, "cpu_count": os.cpu_count(), **simd, "python": platform.python_version(), **versions}


def exact_path_hint(recorded: dict, now: dict) -> Optional[str]:
    """How to put this machine on the float path a record was made on, where it is known (README, "Why a
    record does not reproduce"): an Intel record on an AMD machine with AVX-512 (the one measured) needs
    MKL's Intel path; an AVX2 record on an AVX-512 machine needs oneDNN's and NumPy's AVX2 kernels."""
    overrides = now.get("simd_overrides", {})
    if ("Intel" in recorded.get("cpu", "") and "AMD" in now.get("cpu", "") and now.get("simd") == "AVX512"
            and "LD_PRELOAD" not in overrides):
        return ("the record was made on an Intel CPU: to rerun it on its own float path here, gcc -shared -fPIC "
                "-o /tmp/libmkl_intel_path.so benchmarks/mkl_intel_path.c, then LD_PRELOAD=/tmp/libmkl_intel_path.so")
    if recorded.get("simd") == "AVX2" and now.get("simd") == "AVX512" and "ONEDNN_MAX_CPU_ISA" not in overrides:
        return ('the record took the AVX2 path: to rerun it on that path here, ONEDNN_MAX_CPU_ISA=AVX2 '
                'NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR"')
    return None


def git_commit(root: str = ROOT) -> str:
    """HEAD's hash, with "-dirty" if a tracked file differs from it. The records under
    benchmarks/recorded/ do not count: a sweep writes them itself after its first run."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=root, check=True)
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                 text=True, cwd=root).stdout.splitlines()
        dirty = [line for line in changed if not line[3:].startswith("benchmarks/recorded/")]
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_seed(script: str, flags: list[str], seed: int, run_dir: str) -> dict:
    """Run the script for one seed; return its eval points (step, return, success rate, per-episode
    returns) and the last value of each of FINAL_SCALARS ({} if the run failed)."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), PYTHONWARNINGS="ignore")
    seed_dir = os.path.join(run_dir, f"seed{seed}")
    cmd = [sys.executable, script, *flags, "--seed", str(seed), "--run-dir", seed_dir]
    os.makedirs(seed_dir, exist_ok=True)
    earlier = set(os.listdir(seed_dir)) | {"log.txt"}  # a reused --run-dir may hold the folders of earlier runs
    log_path = os.path.join(seed_dir, "log.txt")
    print(f"running seed {seed}: {' '.join(cmd[1:])}\n  progress: {log_path}", flush=True)
    start = time.time()
    with open(log_path, "w") as log:
        returncode = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT).returncode
    if returncode != 0:
        with open(log_path) as log:
            tail = [line for line in log.read().strip().splitlines() if "WARNING" not in line][-5:]
        print(f"seed {seed}: the script failed (exit {returncode}):\n  " + "\n  ".join(tail))
        return {}
    (folder,) = [os.path.join(seed_dir, name) for name in os.listdir(seed_dir) if name not in earlier]
    with open(os.path.join(folder, "eval_history.json")) as f:
        evals = json.load(f)["evals"]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(folder, size_guidance={"scalars": 0})
    events.Reload()
    return {"evals": [{k: e[k] for k in ("step", "episodic_return", "success_rate", "returns")} for e in evals],
            "final_scalars": {key: events.Scalars(key)[-1].value for key in FINAL_SCALARS},
            "wall_seconds": round(time.time() - start, 1)}


def seed_score(evals: list[dict]) -> float:
    """Mean eval return over the last third of the eval points (at least one)."""
    tail = evals[-max(1, len(evals) // 3):]
    return float(np.mean([e["episodic_return"] for e in tail]))


def number(eval_point: Optional[dict], key: str) -> str:
    return f"{eval_point[key]:.4f}" if eval_point else "-"


def compare(record: dict, now: dict, exact: bool) -> bool:
    """Print recorded vs now per seed and eval point; return True if the rerun passes."""
    passed = True
    print(f"\n{'seed':>4} {'step':>9} {'recorded':>10} {'now':>10} {'success rec/now':>16}  {'':s}")
    for seed, run_now in now.items():
        run_rec = record["runs"][str(seed)]
        if not run_now:
            print(f"{seed:>4}  the rerun failed")
            passed = False
            continue
        evals_rec, evals_now = run_rec["evals"], run_now["evals"]
        for i in range(max(len(evals_rec), len(evals_now))):
            rec = evals_rec[i] if i < len(evals_rec) else None
            cur = evals_now[i] if i < len(evals_now) else None
            same = rec is not None and cur is not None and rec == cur
            mark = ("equal" if same else "DIFFERS") if exact else ""
            if exact and not same:
                passed = False
            step = (rec or cur)["step"]
            print(f"{seed:>4} {step:>9} {number(rec, 'episodic_return'):>10} {number(cur, 'episodic_return'):>10} "
                  f"{number(rec, 'success_rate'):>7}/{number(cur, 'success_rate'):<8}  {mark}")
        if exact:
            for key, value in run_rec["final_scalars"].items():
                same = run_now["final_scalars"].get(key) == value
                passed = passed and same
                print(f"{seed:>4} {'last':>9} {key}: {value:.6g} / {run_now['final_scalars'].get(key, float('nan')):.6g}"
                      f"  {'equal' if same else 'DIFFERS'}")
    if not exact:
        recorded_scores = [seed_score(run["evals"]) for run in record["runs"].values()]
        now_scores = [seed_score(run["evals"]) for run in now.values() if run]
        m, s = float(np.mean(recorded_scores)), float(np.std(recorded_scores, ddof=1)) if len(recorded_scores) > 1 else 0.0
        s = max(s, 0.05 * abs(m) + 1.0)
        threshold = m - 2 * s / np.sqrt(max(len(now_scores), 1)) - 2 * s
        now_mean = float(np.mean(now_scores)) if now_scores else float("nan")
        passed = passed and bool(now_mean >= threshold)
        print(f"\nscore (mean eval return, last third): recorded {m:.1f} +- {s:.1f} over {len(recorded_scores)} "
              f"seeds, now {now_mean:.1f} over {len(now_scores)}; regression below {threshold:.1f}")
    return passed


def main(args: Args) -> int:
    script = os.path.abspath(args.script)
    if not os.path.isfile(script):
        print(f"error: {args.script}: no such script", file=sys.stderr)
        return 2
    if args.tier not in TIER_FLAGS:
        print(f"error: --tier must be one of {', '.join(TIER_FLAGS)}, got {args.tier!r}", file=sys.stderr)
        return 2
    stem = os.path.splitext(os.path.basename(script))[0]
    record_path = args.record or os.path.join(RECORDED, f"{stem}.{args.tier}.json")
    flags = TIER_FLAGS[args.tier]
    fingerprint = platform_fingerprint()

    if args.write:
        seeds = args.seeds or TIER_SEEDS[args.tier]
    else:
        if not os.path.isfile(record_path):
            print(f"error: no record {record_path}; make one with --write", file=sys.stderr)
            return 2
        with open(record_path) as f:
            record = json.load(f)
        flags = record["flags"]
        seeds = args.seeds or [int(s) for s in record["runs"]]
        unknown = [s for s in seeds if str(s) not in record["runs"]]
        if unknown:
            print(f"error: seeds {unknown} are not in {record_path} (recorded: {list(record['runs'])})", file=sys.stderr)
            return 2

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = args.run_dir or tmp
        now = {seed: run_seed(script, flags, seed, run_dir) for seed in seeds}

    if args.write:
        if not all(now.values()):
            print("error: a run failed; nothing written", file=sys.stderr)
            return 2
        record = {"script": os.path.basename(script), "tier": args.tier,
                  "command": f"python {os.path.basename(script)} {' '.join(flags)} --seed SEED",
                  "flags": flags, "commit": git_commit(), "platform": fingerprint,
                  "runs": {str(seed): run for seed, run in now.items()}}
        os.makedirs(os.path.dirname(os.path.abspath(record_path)), exist_ok=True)
        with open(record_path, "w") as f:
            json.dump(record, f, indent=1)
        print(f"wrote {record_path}")
        return 0

    # One torch thread fixes the order of every float reduction; env workers are deterministic per seed
    # (tests/test_smoke.py runs the same seed twice with async envs and compares eval returns).
    bit_reproducible = "--torch-threads" in flags and flags[flags.index("--torch-threads") + 1] == "1"
    same_platform = record["platform"] == fingerprint
    exact = bit_reproducible and same_platform
    if exact:
        print("rule: exact equality (same platform, bit-reproducible flags)")
    else:
        why = "platform differs: " + ", ".join(
            f"{k} {record['platform'].get(k)} -> {v}" for k, v in fingerprint.items() if record["platform"].get(k) != v
        ) if not same_platform else "flags are not bit-reproducible"
        print(f"rule: seed-spread tolerance ({why})")
        hint = exact_path_hint(record["platform"], fingerprint)
        if hint:
            print(f"note: {hint}")
    passed = compare(record, now, exact)
    print(f"\n{'PASS' if passed else 'REGRESSION'}: {os.path.basename(script)} {args.tier} tier vs {record_path}")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
