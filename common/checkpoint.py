"""Atomic, verified checkpoint files.

A checkpoint is written to a temp file in the same folder, fsynced, then renamed over the old one,
so a kill at any moment leaves either the previous checkpoint or the new one, never half of one.
The file starts with a magic tag, the payload length and its SHA-256, so a truncated or corrupted
file is detected and named instead of being unpickled as garbage.
"""

from __future__ import annotations

import hashlib
import os
import struct

import torch

MAGIC = b"GSFPPO-CKPT-v1\n"
_HEADER = struct.Struct("<Q32s")  # payload length, sha256 digest


class CheckpointError(RuntimeError):
    """The checkpoint file is missing, truncated or corrupted."""


def save_checkpoint(state: dict, path: str) -> int:
    """Write `state` (anything torch.save accepts) atomically to `path`; return its size in bytes.

    torch.save streams straight into the temp file and the checksum is computed by reading it
    back, so no second in-memory copy of a 1 GB frame buffer is ever made (an in-memory payload
    peaked at 12 GB resident for a 1.2 GB buffer, benchmarks/throughput.py --memory).
    """
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp_path = f"{path}.tmp.{os.getpid()}"
    start = len(MAGIC) + _HEADER.size
    with open(tmp_path, "w+b") as f:
        f.write(MAGIC)
        f.write(_HEADER.pack(0, bytes(32)))  # placeholder until the payload is known
        torch.save(state, f)
        length = f.tell() - start
        f.seek(start)
        digest = _sha256(f, length)
        f.seek(len(MAGIC))
        f.write(_HEADER.pack(length, digest))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp_path, path)
    # fsync the folder so the rename itself survives a power cut.
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return start + length


def _sha256(f, length: int, chunk: int = 1 << 24) -> bytes:
    """SHA-256 of the next `length` bytes of `f`, read in 16 MB chunks."""
    digest = hashlib.sha256()
    while length > 0:
        block = f.read(min(chunk, length))
        if not block:
            break
        digest.update(block)
        length -= len(block)
    return digest.digest()


def load_checkpoint(path: str, map_location="cpu") -> dict:
    """Read and verify a checkpoint written by `save_checkpoint`; raise CheckpointError if bad."""
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint {path} does not exist")
    start = len(MAGIC) + _HEADER.size
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise CheckpointError(f"checkpoint {path} is not a GSF-PPO checkpoint (bad header)")
        header = f.read(_HEADER.size)
        if len(header) < _HEADER.size:
            raise CheckpointError(f"checkpoint {path} is truncated (header incomplete)")
        length, digest = _HEADER.unpack(header)
        payload_bytes = os.fstat(f.fileno()).st_size - start
        if payload_bytes != length:
            raise CheckpointError(f"checkpoint {path} is truncated ({payload_bytes} of {length} payload bytes)")
        if _sha256(f, length) != digest:
            raise CheckpointError(f"checkpoint {path} is corrupted (checksum mismatch)")
        f.seek(start)
        return torch.load(f, map_location=map_location, weights_only=False)
