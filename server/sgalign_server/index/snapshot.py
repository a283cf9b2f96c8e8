"""The index snapshot file: a JSON header, binary blobs streamed in and out, a SHA-256 seal.

Layout: ``MAGIC | header length (u64 LE) | header (UTF-8 JSON) | blob 0 | blob 1 | ... |
footer (JSON: the blob sizes) | footer length (u64 LE) | sha256``, the checksum covering every
byte before it. Blobs are streamed (a FAISS index of a million vectors is 2 GB: no copy of it is
ever held in memory); the sizes go in the footer because they are known only once written.

Written to a temporary file, fsynced and renamed into place, so a crash leaves the old snapshot
or the new one, never half of one. Reading verifies the checksum over the whole file *before*
anything is parsed (a corrupted length field could otherwise make a parser allocate wildly).
No pickle: loading a snapshot executes nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Callable, Iterator, TypeVar

MAGIC = b"SGALIGN-INDEX\x00v2\n"
_U64 = struct.Struct("<Q")
_DIGEST = 32
_CHUNK = 16 << 20

T = TypeVar("T")
#: A blob writer gets ``write(bytes-like)`` and writes its blob through it.
BlobWriter = Callable[[Callable[[bytes], None]], None]
#: A blob consumer gets ``read(n) -> bytes`` (at most n bytes, b"" at the blob's end).
BlobConsumer = Callable[[Callable[[int], bytes]], T]


class SnapshotError(RuntimeError):
    """A snapshot that is missing, truncated, corrupted or of another format."""


def write_snapshot(path: str | os.PathLike, header: dict, blobs: list[BlobWriter]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256()
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            def put(data) -> None:  # noqa: ANN001 - any bytes-like
                digest.update(data)
                f.write(data)

            head = json.dumps(header, sort_keys=True).encode()
            for part in (MAGIC, _U64.pack(len(head)), head):
                put(part)
            sizes = []
            for write_blob in blobs:
                start = f.tell()
                write_blob(put)
                sizes.append(f.tell() - start)
            foot = json.dumps({"blob_sizes": sizes}).encode()
            put(foot)
            put(_U64.pack(len(foot)))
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


class SnapshotFile:
    """An opened, verified snapshot: ``header``, ``blob_sizes`` and :meth:`read_blob`."""

    def __init__(self, path: Path, f: BinaryIO, header: dict, offsets: list[int], sizes: list[int]):
        self.path, self._f, self.header, self._offsets, self.blob_sizes = path, f, header, offsets, sizes

    def read_blob(self, i: int, consume: BlobConsumer[T]) -> T:
        """Run ``consume`` on a reader bounded to blob ``i``."""
        self._f.seek(self._offsets[i])
        left = self.blob_sizes[i]

        def read(n: int) -> bytes:
            nonlocal left
            data = self._f.read(min(int(n), left))
            left -= len(data)
            return data

        return consume(read)


@contextmanager
def open_snapshot(path: str | os.PathLike) -> Iterator[SnapshotFile]:
    """Open and verify a snapshot; raises SnapshotError naming what is wrong."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise SnapshotError(f"snapshot {path}: cannot read ({exc})") from exc
    with f:
        yield _verified(path, f)


def _verified(path: Path, f: BinaryIO) -> SnapshotFile:
    size = os.fstat(f.fileno()).st_size
    if f.read(len(MAGIC)) != MAGIC:
        raise SnapshotError(f"snapshot {path}: not an sgalign index snapshot of this format (bad magic)")
    if size < len(MAGIC) + 2 * _U64.size + _DIGEST:
        raise SnapshotError(f"snapshot {path}: truncated ({size} bytes)")
    digest, left = hashlib.sha256(MAGIC), size - _DIGEST - len(MAGIC)
    while left:
        chunk = f.read(min(_CHUNK, left))
        if not chunk:
            raise SnapshotError(f"snapshot {path}: truncated while reading")
        digest.update(chunk)
        left -= len(chunk)
    if f.read(_DIGEST) != digest.digest():
        raise SnapshotError(f"snapshot {path}: checksum mismatch (corrupted or truncated)")
    try:
        f.seek(size - _DIGEST - _U64.size)
        (foot_len,) = _U64.unpack(f.read(_U64.size))
        f.seek(size - _DIGEST - _U64.size - foot_len)
        sizes = [int(n) for n in json.loads(f.read(foot_len))["blob_sizes"]]
        f.seek(len(MAGIC))
        (head_len,) = _U64.unpack(f.read(_U64.size))
        header = json.loads(f.read(head_len))
    except (ValueError, KeyError, TypeError, struct.error) as exc:
        raise SnapshotError(f"snapshot {path}: unreadable header or footer ({exc})") from exc
    offsets, offset = [], len(MAGIC) + _U64.size + head_len
    for n in sizes:
        offsets.append(offset)
        offset += n
    if offset + foot_len + _U64.size + _DIGEST != size:
        raise SnapshotError(f"snapshot {path}: blob sizes do not add up to the file length")
    return SnapshotFile(path, f, header, offsets, sizes)
