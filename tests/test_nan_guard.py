"""A NaN planted in an observation stops the run with a message naming the step and the term."""

import os
import subprocess
import sys

from test_smoke import ROOT, SMALL

POISONED_RUN = """
import sys
import numpy as np
import common.envs as envs
import gsf_ppo_cartpole as gsf
import tyro

clean_observation = envs.DMCEnv._observation

def poisoned_observation(self, time_step):  # a test wrapper: NaN in the 700th observation
    obs = clean_observation(self, time_step)
    self.calls = getattr(self, "calls", 0) + 1
    return np.full_like(obs, np.nan) if self.calls == 700 else obs

envs.DMCEnv._observation = poisoned_observation
sys.argv = ["gsf_ppo_cartpole.py"] + sys.argv[1:]
try:
    gsf.main(tyro.cli(gsf.Args))
except gsf.NonFiniteError as exc:
    print(f"error: {exc}", file=sys.stderr)
    sys.exit(3)
"""


def test_nan_observation_stops_the_run_with_the_promised_message(tmp_path):
    cmd = [sys.executable, "-c", POISONED_RUN, "--run-dir", str(tmp_path), *SMALL, "--obs-type", "state",
           "--vector-env", "sync"]
    result = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300,
                            env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert result.returncode == 3, result.stderr[-2000:]
    # Env 0's 700th observation: 2 resets + 698 steps; 2 envs x action repeat 2 = 4 env steps a step.
    assert "error: non-finite observation at env step 2792" in result.stderr
    # the checkpoints written before the NaN are intact and load
    from common.checkpoint import load_checkpoint
    import glob

    (ckpt,) = glob.glob(os.path.join(str(tmp_path), "*", "last.ckpt"))
    assert load_checkpoint(ckpt)["global_step"] < 2792
