"""Atomic, verified checkpoint files.

A checkpoint is written to a temp file in the same folder, fsynced, then renamed over the old one,
so a kill at any moment leaves either the previous checkpoint or the new one, never half of one.
The file starts with a magic tag, the payload length and its SHA-256, so a truncated or corrupted
file is detected and named instead of being unpickled as garbage.
"""

from __future__ import annotations

import hashlib
import io
import os
import struct

import torch

MAGIC = b"GSFPPO-CKPT-v1\n"
_HEADER = struct.Struct("<Q32s")  # payload length, sha256 digest


class CheckpointError(RuntimeError):
    """The checkpoint file is missing, truncated or corrupted."""


def save_checkpoint(state: dict, path: str) -> int:
    """Write `state` (anything torch.save accepts) atomically to `path`; return its size in bytes."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    payload = buffer.getvalue()
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp_path = f"{path}.tmp.{os.getpid()}"
    with open(tmp_path, "wb") as f:
        f.write(MAGIC)
        f.write(_HEADER.pack(len(payload), hashlib.sha256(payload).digest()))
        f.write(payload)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp_path, path)
    # fsync the folder so the rename itself survives a power cut.
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return len(MAGIC) + _HEADER.size + len(payload)


def load_checkpoint(path: str, map_location="cpu") -> dict:
    """Read and verify a checkpoint written by `save_checkpoint`; raise CheckpointError if bad."""
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint {path} does not exist")
    with open(path, "rb") as f:
        data = f.read()
    if not data.startswith(MAGIC):
        raise CheckpointError(f"checkpoint {path} is not a GSF-PPO checkpoint (bad header)")
    offset = len(MAGIC)
    if len(data) < offset + _HEADER.size:
        raise CheckpointError(f"checkpoint {path} is truncated (header incomplete)")
    length, digest = _HEADER.unpack_from(data, offset)
    payload = data[offset + _HEADER.size :]
    if len(payload) != length:
        raise CheckpointError(f"checkpoint {path} is truncated ({len(payload)} of {length} payload bytes)")
    if hashlib.sha256(payload).digest() != digest:
        raise CheckpointError(f"checkpoint {path} is corrupted (checksum mismatch)")
    return torch.load(io.BytesIO(payload), map_location=map_location, weights_only=False)
