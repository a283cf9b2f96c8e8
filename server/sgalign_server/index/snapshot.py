"""The index snapshot file: a JSON header and binary blobs, sealed by a SHA-256 checksum.

Layout: ``MAGIC | header length (u64 LE) | header (UTF-8 JSON) | blob 0 | blob 1 | ... | sha256``,
the checksum covering everything before it; the header lists each blob's length. Written to a
temporary file, fsynced and renamed into place, so a crash leaves the old snapshot or the new
one, never half of one. No pickle: loading a snapshot executes nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import tempfile
from pathlib import Path

MAGIC = b"SGALIGN-INDEX\x00v1\n"


class SnapshotError(RuntimeError):
    """A snapshot that is missing, truncated, corrupted or of another format."""


def write_snapshot(path: str | os.PathLike, header: dict, blobs: list) -> None:
    """``blobs``: bytes-like objects (bytes, memoryview, uint8 numpy arrays), written without copies."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blobs = [memoryview(b).cast("B") for b in blobs]
    head = json.dumps({**header, "blob_sizes": [b.nbytes for b in blobs]}, sort_keys=True).encode()
    digest = hashlib.sha256()
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            for part in (MAGIC, struct.pack("<Q", len(head)), head, *blobs):
                f.write(part)
                digest.update(part)
            f.write(digest.digest())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def read_snapshot(path: str | os.PathLike) -> tuple[dict, list[memoryview]]:
    """(header, blobs as views into the file's bytes); raises SnapshotError naming what is wrong."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SnapshotError(f"snapshot {path}: cannot read ({exc})") from exc
    if not data.startswith(MAGIC):
        raise SnapshotError(f"snapshot {path}: not an sgalign index snapshot (bad magic)")
    if len(data) < len(MAGIC) + 8 + 32:
        raise SnapshotError(f"snapshot {path}: truncated ({len(data)} bytes)")
    view = memoryview(data)  # slices of a view copy nothing (a snapshot can be gigabytes)
    body, stored = view[:-32], bytes(view[-32:])
    if hashlib.sha256(body).digest() != stored:
        raise SnapshotError(f"snapshot {path}: checksum mismatch (corrupted or truncated)")
    (head_len,) = struct.unpack_from("<Q", body, len(MAGIC))
    start = len(MAGIC) + 8
    try:
        header = json.loads(bytes(body[start:start + head_len]))
        sizes = [int(n) for n in header["blob_sizes"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise SnapshotError(f"snapshot {path}: unreadable header ({exc})") from exc
    offset, blobs = start + head_len, []
    for n in sizes:
        blobs.append(body[offset:offset + n])
        offset += n
    if offset != len(body):
        raise SnapshotError(f"snapshot {path}: blob sizes do not add up to the file length")
    return header, blobs
