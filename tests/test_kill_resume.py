"""A run killed with SIGKILL at a random moment after its first checkpoint, then resumed, ends
with the same eval returns as a run never killed (state mode, CPU)."""

import json
import os
import random
import signal
import subprocess
import sys
import time

from test_smoke import ROOT, SMALL, only_run_dir, run_script

FLAGS = ["--obs-type", "state", "--vector-env", "async", "--total-timesteps", "4000", "--checkpoint-every", "1000",
         "--seed", "5"]


def eval_returns(run_dir):
    with open(os.path.join(run_dir, "eval_history.json")) as f:
        return [(e["step"], e["returns"]) for e in json.load(f)["evals"]]


def test_sigkill_then_resume_matches_uninterrupted_run(tmp_path):
    run_script(tmp_path / "whole", *FLAGS)
    expected = eval_returns(only_run_dir(tmp_path / "whole"))

    killed_dir = tmp_path / "killed"
    cmd = [sys.executable, os.path.join(ROOT, "gsf_ppo_cartpole.py"), "--run-dir", str(killed_dir), *SMALL, *FLAGS]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline:
        runs = list(killed_dir.glob("*/last.ckpt")) if killed_dir.exists() else []
        if runs or proc.poll() is not None:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "run finished before its first checkpoint could be seen"
    time.sleep(random.uniform(0.0, 1.5))
    os.killpg(proc.pid, signal.SIGKILL)  # the learner and its env workers, with no chance to save
    proc.wait()
    run_dir = only_run_dir(killed_dir)
    assert not os.path.exists(os.path.join(run_dir, "eval_history.json")), "the kill came too late to test anything"

    result = run_script(killed_dir, *FLAGS, "--resume", os.path.join(run_dir, "last.ckpt"))
    assert "resumed from" in result.stdout
    assert eval_returns(run_dir) == expected
