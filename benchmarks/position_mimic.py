"""Which of the frame's shortcomings costs the pixel agent? Cartpole in position mode, with the observation
degraded the way camera 0 degrades it, so each shortcoming can be tried alone in a run of minutes.

    python benchmarks/position_mimic.py --hide-pole-beyond 1.45 gsf_ppo_cartpole.py --obs-type position --seed 1
    python benchmarks/position_mimic.py --noise-std 0.03 gsf_ppo_cartpole.py --obs-type position --seed 1

Everything after the script's name goes to the script unchanged; the run is the script's own (same loop, same
logs, same eval), only `DMCEnv`'s observation is changed, in training and in evaluation envs alike:
  * `--hide-pole-beyond X`: while |cart position| > X the pole's (cos, sin) read 0, as if it were out of the
    picture. Camera 0 shows the whole cart only up to |x| ~ 1.45 (`velocity_probe.FRAME_EDGE`; the rail ends at 1.8).
  * `--noise-std S`: Gaussian noise of std S on every entry (x in metres, cos and sin), drawn per env from the
    seed of its reset, so a run stays a function of its seed. At 64x64 one pixel of camera 0 is ~0.06 m.

The position vector of cartpole is [x, cos theta, sin theta] (DMC's `bounded_position`); only that layout is
accepted. Unless the script's flags name one, the run's --exp-name says what was degraded.
"""

from __future__ import annotations

import argparse
import os
import runpy
import sys
from typing import Optional

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POSITION_LAYOUT = ("cart position", "pole cos", "pole sin")


def degrade(position: np.ndarray, rng: Optional[np.random.Generator], hide_pole_beyond: Optional[float],
            noise_std: float) -> np.ndarray:
    """One cartpole position vector [x, cos, sin] as the mimic shows it (a new array)."""
    out = np.array(position, dtype=np.float32, copy=True)
    if hide_pole_beyond is not None and abs(float(position[0])) > hide_pole_beyond:
        out[1:3] = 0.0
    if noise_std > 0:
        out += rng.normal(0.0, noise_std, out.shape).astype(np.float32)
    return out


def install(hide_pole_beyond: Optional[float], noise_std: float) -> None:
    """Patch the class common.envs.DMCEnv, so every env of this process, built before or after, and of the
    vector-env workers it forks, returns degraded observations (anything but cartpole's position vector: an error)."""
    from common import envs

    original_reset, original_observation = envs.DMCEnv.reset, envs.DMCEnv._observation

    def reset(self, *, seed=None, options=None):
        if seed is not None or not hasattr(self, "_mimic_rng"):
            self._mimic_rng = np.random.default_rng([0 if seed is None else seed, 20261214])
        return original_reset(self, seed=seed, options=options)

    def observation(self, time_step):
        vec = original_observation(self, time_step)
        if self.obs_type != "position" or vec.shape != (len(POSITION_LAYOUT),):
            raise SystemExit(f"position_mimic: needs cartpole in position mode ({', '.join(POSITION_LAYOUT)}), "
                             f"got obs_type {self.obs_type!r} of shape {vec.shape}")
        return degrade(vec, self._mimic_rng, hide_pole_beyond, noise_std)

    envs.DMCEnv.reset, envs.DMCEnv._observation = reset, observation


def flag_value(flags: list[str], name: str) -> Optional[str]:
    """The value given to `name` (`--x v`, `--x=v`, or tyro's `--x_y v` spelling), or None; the last one wins."""
    value = None
    spellings = {name, name.replace("-", "_").replace("__", "--", 1)}
    for i, flag in enumerate(flags):
        key, eq, inline = flag.partition("=")
        if key in spellings:
            value = inline if eq else (flags[i + 1] if i + 1 < len(flags) else "")
    return value


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hide-pole-beyond", type=float, default=None,
                        help="hide the pole's (cos, sin) while |x| exceeds this (camera 0's edge: 1.45)")
    parser.add_argument("--noise-std", type=float, default=0.0, help="std of Gaussian noise on every entry")
    parser.add_argument("script", help="gsf_ppo_cartpole.py")
    parser.add_argument("script_flags", nargs=argparse.REMAINDER, help="the script's own flags")
    args = parser.parse_args(argv)
    if args.hide_pole_beyond is None and args.noise_std == 0:
        parser.error("nothing to degrade: give --hide-pole-beyond and/or --noise-std")
    if args.noise_std < 0 or (args.hide_pole_beyond is not None and args.hide_pole_beyond < 0):
        parser.error("--hide-pole-beyond and --noise-std must be >= 0")
    if "cartpole" not in os.path.basename(args.script):
        parser.error(f"the position layout is cartpole's; got script {args.script!r}")
    flags = list(args.script_flags)
    if flag_value(flags, "--obs-type") != "position":
        parser.error("pass --obs-type position to the script: the mimic degrades the position vector")
    if flag_value(flags, "--exp-name") is None:
        stem = os.path.splitext(os.path.basename(args.script))[0]
        tags = ([f"hide{args.hide_pole_beyond:g}"] if args.hide_pole_beyond is not None else []) + \
               ([f"noise{args.noise_std:g}"] if args.noise_std > 0 else [])
        flags += ["--exp-name", "_".join([stem, "mimic", *tags])]
    print(f"position_mimic: hide the pole beyond |x| > {args.hide_pole_beyond}, noise std {args.noise_std}", flush=True)
    sys.path.insert(0, ROOT)
    install(args.hide_pole_beyond, args.noise_std)
    sys.argv = [args.script, *flags]
    runpy.run_path(args.script, run_name="__main__")


if __name__ == "__main__":
    main(sys.argv[1:])
