"""The throughput benchmark runs end to end and prints what its docstring promises."""

import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_throughput_prints_rates_breakdown_and_ratio():
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "throughput.py"), "--script", "gsf_ppo_cartpole.py",
           "--obs-type", "state", "--decisions", "256", "--repeats", "2",
           "--script-flags=--torch-threads 1 --num-envs 2 --num-steps 64 --vector-env sync"]
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    lines = result.stdout.strip().splitlines()
    assert re.fullmatch(r"ratio \d+\.\d\d", lines[-1]), lines[-1]
    assert len([line for line in lines if line.startswith("repeat ")]) == 2
    table = {line.split()[0]: line for line in lines if re.match(r"^[a-z_]+ +\d+\.\d%", line)}
    assert {"env", "encode", "policy", "ppo_update", "vae_update", "total"} <= set(table), table
    assert float(table["total"].split()[1].rstrip("%")) == 100.0
