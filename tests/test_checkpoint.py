"""Atomic, verified checkpoints: a damaged file is named, never unpickled as garbage."""

import os

import pytest
import torch

from common.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def test_round_trip(tmp_path):
    path = str(tmp_path / "a.ckpt")
    state = {"w": torch.arange(10.0), "step": 7, "nested": {"x": [1, 2]}}
    size = save_checkpoint(state, path)
    assert size == os.path.getsize(path)
    loaded = load_checkpoint(path)
    assert loaded["step"] == 7 and torch.equal(loaded["w"], state["w"]) and loaded["nested"] == {"x": [1, 2]}
    assert not [p for p in os.listdir(tmp_path) if ".tmp." in p], "temp file left behind"


def test_overwrite_keeps_a_whole_file(tmp_path):
    path = str(tmp_path / "a.ckpt")
    save_checkpoint({"v": 1}, path)
    save_checkpoint({"v": 2}, path)
    assert load_checkpoint(path)["v"] == 2


def test_truncated_checkpoint_is_detected(tmp_path):
    path = str(tmp_path / "a.ckpt")
    save_checkpoint({"w": torch.randn(1000)}, path)
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    with pytest.raises(CheckpointError, match="truncated") as info:
        load_checkpoint(path)
    assert path in str(info.value)


def test_corrupted_checkpoint_is_detected(tmp_path):
    path = str(tmp_path / "a.ckpt")
    save_checkpoint({"w": torch.randn(1000)}, path)
    with open(path, "r+b") as f:
        f.seek(os.path.getsize(path) - 100)
        f.write(b"\x00garbage\x00")
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(path)


def test_foreign_and_missing_files_are_named(tmp_path):
    foreign = tmp_path / "b.ckpt"
    torch.save({"x": 1}, foreign)
    with pytest.raises(CheckpointError, match="not a GSF-PPO checkpoint"):
        load_checkpoint(str(foreign))
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(str(tmp_path / "missing.ckpt"))
