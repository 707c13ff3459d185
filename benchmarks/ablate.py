"""The ablation table: the thesis's research questions as runs at a fixed budget.

    python benchmarks/ablate.py gsf_ppo_cartpole.py --total-timesteps 100000 --seeds 1 2
    python benchmarks/ablate.py gsf_ppo_cartpole.py --variants full no-novelty   # a subset
    python benchmarks/ablate.py gsf_ppo_cartpole.py --table-only                 # print the recorded table

Each variant is the script's defaults plus a few flags (VARIANTS below). Every finished run is
written at once to the record (default benchmarks/recorded/<script>.ablation.json) with its
command, commit, machine and every eval point, so a killed sweep picks up where it stopped: a
variant and seed already recorded under the same flags and the same script defaults is not run again.
A row recorded under other flags or script defaults does not belong with new runs: the sweep stops
before running anything and names it, and --replace-stale starts such rows afresh (their old runs
are dropped from the record).

Score of a run: its mean eval return over the last third of the eval points (as in regress.py);
the table shows it per seed, the mean and std across seeds (population std), the difference from the
full method paired over the seeds both rows hold (mean ± its standard error, over n seeds), and the
final eval return.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import sys
import tempfile
from dataclasses import dataclass
from typing import Optional

import numpy as np
import tyro

from regress import RECORDED, git_commit, platform_fingerprint, run_seed, seed_score

# name -> (flags on top of the defaults, the question it answers)
VARIANTS = {
    "full": ([], "the full method"),
    "no-novelty": (["--w1", "0"], "does the goal-discovery (novelty) term of eq. 4.9 help? (w1 = 0)"),
    "no-lp": (["--w2", "0", "--goal-epsilon", "1"],
              "does learning progress help? (no LP reward, goals sampled uniformly)"),
    "no-goal-conditioning": (["--no-goal-conditioned"], "does the policy need to see the goal?"),
    "no-latent-stacking": (["--latent-stack", "1"], "thesis Q3: does stacking latents over time help?"),
    "pure-intrinsic": (["--extrinsic-coef", "0"], "intrinsic reward only, scored on the task reward"),
    "plain-ppo-on-latents": (["--w1", "0", "--w2", "0", "--w-goal", "0", "--no-goal-conditioned"],
                             "PPO on the same stacked VAE latents, task reward only, no goals"),
}


@dataclass
class Args:
    script: tyro.conf.Positional[str]
    """the script to ablate, e.g. gsf_ppo_cartpole.py"""
    total_timesteps: int = 100_000
    """env steps per run (the fixed budget)"""
    eval_every: int = 10_000
    """env steps between evaluations"""
    seeds: tuple[int, ...] = (1,)
    """seeds per variant"""
    variants: Optional[list[str]] = None
    """run only these variants (default: all, in the order of VARIANTS)"""
    flags: str = ""
    """extra flags for every variant, one string, e.g. --flags='--beta 1'"""
    record: Optional[str] = None
    """the record to fill (default: benchmarks/recorded/<script>.ablation.json)"""
    run_dir: Optional[str] = None
    """keep the runs' folders here (default: a temporary folder)"""
    table_only: bool = False
    """print the table of the record and run nothing"""
    replace_stale: bool = False
    """start afresh the rows recorded under other flags or script defaults (default: stop and name them)"""


def script_defaults(script: str) -> dict:
    """The script's Args defaults, as a row's runs depend on them as much as on its flags."""
    if os.path.dirname(script) not in sys.path:
        sys.path.insert(0, os.path.dirname(script))  # the script imports common/ from beside it
    module = importlib.import_module(os.path.basename(script)[: -len(".py")])
    return json.loads(json.dumps(dataclasses.asdict(module.Args())))  # as the record stores them


def paired_difference(seeds: dict, full_seeds: dict) -> str:
    """Score minus the full method's on each seed both hold: the mean ± its standard error, and n.

    Paired because part of a seed's luck is shared by every variant (the same seed gives them the same
    starting states), and pairing takes that part out of the difference's spread."""
    shared = sorted(set(seeds) & set(full_seeds), key=int)
    if not shared:
        return "no shared seed"
    diffs = [seed_score(seeds[s]["evals"]) - seed_score(full_seeds[s]["evals"]) for s in shared]
    if len(diffs) == 1:
        return f"{diffs[0]:+.1f} (1)"
    return f"{np.mean(diffs):+.1f} ± {np.std(diffs, ddof=1) / np.sqrt(len(diffs)):.1f} ({len(diffs)})"


def as_flag(name: str, value) -> str:
    """One Args field as the command line spells it (tyro: dashes, --x / --no-x for a bool)."""
    flag = name.replace("_", "-")
    if isinstance(value, bool):
        return f"--{flag}" if value else f"--no-{flag}"
    if isinstance(value, list):
        return f"--{flag} {' '.join(str(v) for v in value)}"
    return f"--{flag} {value}"


def earlier_defaults(recorded: dict, today: dict) -> tuple[list[str], list[str]]:
    """What a row's runs had that the script's defaults no longer give: the flags that set each changed default
    back, and the fields the record does not hold (added to the script after the row ran)."""
    flags = [as_flag(k, v) for k, v in sorted(recorded.items()) if k in today and today[k] != v]
    return flags, sorted(k for k in today if k not in recorded)


def table(record: dict, today: Optional[dict] = None) -> str:
    """The record as a markdown table; given the script's defaults now (`today`), a line above it names the rows
    recorded under other defaults and the flags that rerun them, since "(defaults)" then means the old ones."""
    budgets = sorted({" ".join(e["flags"][:4]) for e in record["variants"].values() if e["seeds"]})
    lines = [f"runs: {', '.join(budgets)} (flags beyond the variant's below; score: mean eval return, last third)"]
    stale = {}
    for name in VARIANTS:
        entry = record["variants"].get(name)
        if today is not None and entry and entry["seeds"] and "defaults" in entry:
            flags, missing = earlier_defaults(entry["defaults"], today)
            if flags or missing:
                stale.setdefault((tuple(flags), tuple(missing)), []).append(name)
    recorded = [name for name in VARIANTS if record["variants"].get(name, {}).get("seeds")]
    for (flags, missing), names in stale.items():
        line = f"{'every row' if names == recorded else ', '.join(names)}: recorded under other script defaults than today's"
        line += f"; add `{' '.join(flags)}` to rerun them" if flags else ""
        line += f" (fields the record predates: {', '.join(missing)})" if missing else ""
        lines.append(line)
    lines += ["", "| variant | flags | score per seed | mean ± std | against full, paired (n seeds) | "
              "final eval return per seed |",
              "|---|---|---|---|---|---|"]
    full = record["variants"].get("full", {}).get("seeds", {})
    for name in VARIANTS:
        entry = record["variants"].get(name)
        if not entry or not entry["seeds"]:
            continue
        runs = [entry["seeds"][s] for s in sorted(entry["seeds"], key=int)]
        scores = [seed_score(r["evals"]) for r in runs]
        finals = [r["evals"][-1]["episodic_return"] for r in runs]
        seeds = ", ".join(f"s{s}: {v:.1f}" for s, v in zip(sorted(entry["seeds"], key=int), scores))
        spread = f"{np.mean(scores):.1f} ± {np.std(scores):.1f}" if len(scores) > 1 else f"{scores[0]:.1f}"
        lines.append(f"| {name} | `{' '.join(VARIANTS[name][0]) or '(defaults)'}` | {seeds} | {spread} | "
                     f"{paired_difference(entry['seeds'], full) if name != 'full' else '–'} | "
                     f"{', '.join(f'{v:.1f}' for v in finals)} |")
    return "\n".join(lines)


def main(args: Args) -> int:
    script = os.path.abspath(args.script)
    if not os.path.isfile(script):
        print(f"no such script: {args.script}")
        return 2
    unknown = [v for v in args.variants or [] if v not in VARIANTS]
    if unknown:
        print(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
        return 2
    record_path = args.record or os.path.join(RECORDED, os.path.basename(script)[: -len(".py")] + ".ablation.json")
    record = {"variants": {}}
    if os.path.isfile(record_path):
        with open(record_path) as f:
            record = json.load(f)
    if args.table_only:
        print(table(record, script_defaults(script)))
        return 0
    base = ["--total-timesteps", str(args.total_timesteps), "--eval-every", str(args.eval_every),
            "--checkpoint-every", "0", *args.flags.split()]
    run_dir = args.run_dir or tempfile.mkdtemp(prefix="ablate_")
    defaults = script_defaults(script)
    stale = [name for name in args.variants or list(VARIANTS) if record["variants"].get(name, {}).get("seeds")
             and (record["variants"][name]["flags"] != base + VARIANTS[name][0]
                  or record["variants"][name].get("defaults") != defaults)]
    if stale and not args.replace_stale:
        # Rerunning would drop the recorded seeds of these rows: a record is results, so say so and run nothing.
        print(f"{record_path}: rows {', '.join(stale)} were recorded under other flags or script defaults than this "
              f"sweep's; new runs would replace their seeds. Use another --record, or --replace-stale to start them "
              f"afresh (--table-only shows the flags that rerun them as recorded).")
        return 2
    for name in args.variants or list(VARIANTS):
        flags = base + VARIANTS[name][0]
        entry = record["variants"].setdefault(name, {"flags": flags, "defaults": defaults,
                                                     "question": VARIANTS[name][1], "seeds": {}})
        if entry["flags"] != flags or entry.get("defaults") != defaults:
            # another budget, extra flags or other script defaults: the old runs do not belong in this row
            entry.update(flags=flags, defaults=defaults, seeds={})
        for seed in args.seeds:
            if str(seed) in entry["seeds"]:
                print(f"{name} seed {seed}: already recorded, skipped")
                continue
            result = run_seed(script, flags, seed, os.path.join(run_dir, name))
            if not result:
                return 1
            result.update(commit=git_commit(), command=f"python {os.path.basename(script)} {' '.join(flags)} "
                          f"--seed {seed}", machine=platform_fingerprint())
            entry["seeds"][str(seed)] = result
            os.makedirs(os.path.dirname(record_path), exist_ok=True)
            with open(record_path + ".tmp", "w") as f:
                json.dump(record, f, indent=1)
            os.replace(record_path + ".tmp", record_path)
            print(f"{name} seed {seed}: score {seed_score(result['evals']):.1f}, "
                  f"final {result['evals'][-1]['episodic_return']:.1f}, {result['wall_seconds']:.0f} s", flush=True)
    print(table(record, defaults))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Args)))
