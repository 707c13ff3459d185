"""TensorBoard writer set-up and the terminal progress line."""

from __future__ import annotations

import dataclasses
import sys
import time
from collections import defaultdict
from contextlib import contextmanager

from torch.utils.tensorboard import SummaryWriter


def make_writer(run_dir: str, args, purge_step: int | None = None) -> SummaryWriter:
    """A SummaryWriter for `run_dir` with the flags as a markdown table (CleanRL's layout).

    On resume, `purge_step` drops any events a killed run wrote after its last checkpoint, so
    TensorBoard shows no duplicated points.
    """
    writer = SummaryWriter(run_dir, purge_step=purge_step)
    if purge_step is None:
        rows = "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())
        writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{rows}")
    return writer


class ProgressLine:
    """One line on the terminal: steps, steps/s, ETA, last eval return and success rate."""

    def __init__(self, total_steps: int, start_step: int = 0, stream=sys.stdout):
        self.total_steps, self.start_step, self.stream = total_steps, start_step, stream
        self.start_time = time.time()
        self.last_eval = "eval -"

    def set_eval(self, episodic_return: float, success_rate: float) -> None:
        self.last_eval = f"eval return {episodic_return:.1f} success {100 * success_rate:.0f}%"

    def steps_per_second(self, step: int) -> float:
        return (step - self.start_step) / max(time.time() - self.start_time, 1e-9)

    def update(self, step: int) -> str:
        sps = self.steps_per_second(step)
        eta = max(0, self.total_steps - step) / sps if sps > 0 else float("inf")
        line = (
            f"step {step:>9,}/{self.total_steps:,} | {sps:6.0f} steps/s | "
            f"ETA {_format_seconds(eta)} | {self.last_eval}"
        )
        # A carriage return on a terminal, plain lines in a log file.
        end = "\r" if self.stream.isatty() else "\n"
        print(line, end=end, file=self.stream, flush=True)
        return line


class PhaseTimer:
    """Wall-clock seconds spent in each named phase of the training loop.

    `with timer("env"): ...` adds the block's duration to `timer.seconds["env"]`. The training
    loop logs the shares as `time/<phase>` and returns them; benchmarks/throughput.py prints them.
    """

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, phase: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] += time.perf_counter() - start

    def shares(self, total_seconds: float) -> dict[str, float]:
        """Each phase's fraction of `total_seconds`, plus "other" for the time no phase claimed."""
        shares = {phase: s / max(total_seconds, 1e-9) for phase, s in self.seconds.items()}
        shares["other"] = max(0.0, 1.0 - sum(shares.values()))
        return shares


def _format_seconds(seconds: float) -> str:
    if seconds == float("inf"):
        return "--:--:--"
    seconds = int(seconds)
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"
