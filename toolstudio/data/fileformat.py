"""The `.tsd` dataset file: a magic, then CRC-framed records appended one kept move at a time.

Why this shape: collection appends; a crash, SIGKILL or Ctrl-C must lose at most what was in
flight, and training must read a 10× paper-sized file without loading it. So the file is a log
of records (a header, then tools, kept moves and tool ends; payloads in `records.py`), each
framed by its length and CRCs. The length has its own CRC so that a flipped bit in a length
field is reported as corruption instead of looking like a truncated tail (which would silently
drop everything after it). A truncated tail (an incomplete last record, a last record whose body
CRC fails, or zero bytes, what a power loss can leave) is dropped with a warning and cut off by
`--resume`; anything else that does not check out is corruption and the file is refused. Each
record is flushed when written; `fsync` runs at most every `fsync_interval` seconds and on
close, so a power loss loses at most that much. The layout byte by byte: docs/dataset.md.

    MAGIC (8 bytes) | FORMAT_VERSION (u32 LE) | record | record | ...
    record = length (u32) | crc32(length) (u32) | body (kind: 1 byte + payload) | crc32(body) (u32)
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import time
import warnings
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from toolstudio.inputs import check_input_file

MAGIC = b"\x89TSD\r\n\x1a\n"  # binary-safe like PNG's: text-mode mangling breaks it visibly
FORMAT_VERSION = 1
PREAMBLE_SIZE = len(MAGIC) + 4
_PREFIX = struct.Struct("<II")  # length, crc32(length)
_CRC = struct.Struct("<I")
MAX_RECORD = 1 << 30  # a length beyond this is corruption, not a record

KIND_HEADER = b"H"
KIND_TOOL = b"T"
KIND_MOVE = b"M"
KIND_TOOL_END = b"E"
KINDS = (KIND_HEADER, KIND_TOOL, KIND_MOVE, KIND_TOOL_END)


class DatasetError(ValueError):
    """A dataset file that cannot be used as it is: foreign, corrupt, wrong version, mismatched."""


class TruncatedTailWarning(UserWarning):
    """The file ends in an incomplete record (a crash during writing); it is ignored."""


@dataclass(frozen=True)
class RecordRef:
    """Where a record's payload sits in the file (payload = body without the kind byte)."""

    kind: bytes
    offset: int  # file offset of the payload
    length: int  # payload length


@dataclass(frozen=True)
class ScanResult:
    header: dict[str, Any]
    records: list[RecordRef]  # without the header
    good_end: int  # file offset just after the last intact record
    file_size: int
    tail_problem: str | None  # why the bytes after good_end were ignored, None if there are none


def frame(kind: bytes, payload: bytes) -> bytes:
    body = kind + payload
    length = struct.pack("<I", len(body))
    return _PREFIX.pack(len(body), zlib.crc32(length)) + body + _CRC.pack(zlib.crc32(body))


def _preamble() -> bytes:
    return MAGIC + struct.pack("<I", FORMAT_VERSION)


def _check_preamble(path: Path, head: bytes) -> None:
    if len(head) == 0:
        raise DatasetError(f"{path} is empty, not a toolstudio dataset; collect it again")
    if not head.startswith(MAGIC) and not (len(head) < len(MAGIC) and MAGIC.startswith(head)):
        raise DatasetError(
            f"{path} is not a toolstudio dataset (it starts with {head[:8]!r}); "
            "pass a file written by `toolstudio collect`"
        )
    if len(head) < PREAMBLE_SIZE:
        raise DatasetError(f"{path} is truncated inside its preamble; collect it again")
    (version,) = struct.unpack("<I", head[len(MAGIC) : PREAMBLE_SIZE])
    if version != FORMAT_VERSION:
        newer = "a newer" if version > FORMAT_VERSION else "an older"
        raise DatasetError(
            f"{path} has dataset format version {version}, this toolstudio reads version "
            f"{FORMAT_VERSION} ({newer} toolstudio wrote it); use the matching toolstudio "
            "version or collect the data again"
        )


def scan(
    path: str | Path, on_record: Callable[[RecordRef, bytes], None] | None = None
) -> ScanResult:
    """Check every record's framing and CRC, return their places; a bad middle raises.

    `on_record(ref, payload)` sees each intact non-header record as it is read, so callers can
    build indices in one pass without keeping payloads (the file is read record by record).
    """
    path = Path(path)
    if path.exists():  # a FIFO or a device would block or never end: refused by what it is
        check_input_file(path, "dataset", DatasetError, "give a dataset file of `collect`")
    try:
        f = path.open("rb")
    except OSError as exc:
        raise DatasetError(f"cannot open dataset {path}: {exc.strerror or exc}") from exc
    with f:
        size = os.fstat(f.fileno()).st_size
        _check_preamble(path, f.read(PREAMBLE_SIZE))
        pos = PREAMBLE_SIZE
        header: dict[str, Any] | None = None
        records: list[RecordRef] = []
        tail: str | None = None
        for result in _iter_framed(f, pos, size):
            if isinstance(result, str):  # a tail problem
                tail = result
                break
            ref, payload, end = result
            if header is None:
                if ref.kind != KIND_HEADER:
                    raise DatasetError(f"{path}: the first record is not a header; file is corrupt")
                header = _parse_header(path, payload)
            elif ref.kind == KIND_HEADER:
                raise DatasetError(f"{path}: a second header at byte {ref.offset}; file is corrupt")
            else:
                records.append(ref)
                if on_record is not None:
                    try:
                        on_record(ref, payload)
                    except DatasetError as exc:  # a record's own message names no file
                        raise DatasetError(f"{path}, byte {ref.offset}: {exc}") from None
            pos = end
        if header is None:
            raise DatasetError(
                f"{path} has no complete header ({tail or 'no records'}); the collection "
                "crashed before writing anything: delete it and collect again"
            )
        return ScanResult(header, records, pos, size, tail)


def _iter_framed(f: BinaryIO, pos: int, size: int) -> Iterator[tuple[RecordRef, bytes, int] | str]:
    """Yield (ref, payload, end) per intact record, then a string if the tail is not clean."""
    while pos < size:
        prefix = f.read(_PREFIX.size)
        if len(prefix) < _PREFIX.size:
            yield f"an incomplete record prefix at byte {pos}"
            return
        length, length_crc = _PREFIX.unpack(prefix)
        if length_crc != zlib.crc32(prefix[:4]) or not 1 <= length <= MAX_RECORD:
            if _zeros_to_end(f, pos, size):
                yield f"zero bytes from byte {pos} to the end (an interrupted write)"
                return
            raise DatasetError(
                f"{f.name}: corrupt record header at byte {pos}; the file is damaged "
                "(restore it from a copy or collect again)"
            )
        body = f.read(length + _CRC.size)
        end = pos + _PREFIX.size + length + _CRC.size
        if len(body) < length + _CRC.size:
            yield f"an incomplete record at byte {pos} ({size - pos} of {end - pos} bytes)"
            return
        (crc,) = _CRC.unpack(body[length:])
        if crc != zlib.crc32(body[:length]):
            if end == size:
                yield f"a last record with a bad checksum at byte {pos}"
                return
            raise DatasetError(
                f"{f.name}: checksum mismatch in the record at byte {pos} (not the last one); "
                "the file is damaged (restore it from a copy or collect again)"
            )
        kind = body[:1]
        if kind not in KINDS:
            raise DatasetError(f"{f.name}: unknown record kind {kind!r} at byte {pos}")
        yield RecordRef(kind, pos + _PREFIX.size + 1, length - 1), body[1:length], end
        pos = end


def _zeros_to_end(f: BinaryIO, pos: int, size: int) -> bool:
    f.seek(pos)
    while chunk := f.read(1 << 20):
        if chunk.count(0) != len(chunk):
            return False
    return pos < size


def _parse_header(path: Path, payload: bytes) -> dict[str, Any]:
    try:
        header = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable header ({exc}); file is corrupt") from exc
    if not isinstance(header, dict) or header.get("format") != "toolstudio-dataset":
        raise DatasetError(f"{path}: the header does not describe a toolstudio dataset")
    return header


def warn_tail(path: str | Path, result: ScanResult, action: str) -> None:
    if result.tail_problem:
        lost = result.file_size - result.good_end
        warnings.warn(
            f"{path}: {result.tail_problem}; {action} the last {lost} bytes "
            "(at most the moves that were being written when collection stopped)",
            TruncatedTailWarning,
            stacklevel=3,
        )


class DatasetWriter:
    """Appends records; each is flushed at once, fsync'ed at most every `fsync_interval` s."""

    def __init__(self, f: BinaryIO, path: Path, fsync_interval: float = 1.0) -> None:
        self._f = f
        self.path = path
        self.fsync_interval = fsync_interval
        self._last_sync = time.monotonic()

    @classmethod
    def create(cls, path: str | Path, header: dict[str, Any], **kw: Any) -> DatasetWriter:
        """A new file (an existing one is replaced: the caller decides whether that is allowed)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        f = path.open("wb")
        writer = cls(f, path, **kw)
        try:
            f.write(_preamble())
            writer.write(KIND_HEADER, json.dumps(header, sort_keys=True).encode())
            writer.sync()
        except BaseException:  # a full disk: a file without its header is no dataset at all
            writer.abandon()
            path.unlink(missing_ok=True)
            raise
        return writer

    @classmethod
    def append(cls, path: str | Path, scanned: ScanResult, **kw: Any) -> DatasetWriter:
        """Continue a scanned file: cut a truncated tail off, then append after the last record."""
        path = Path(path)
        f = path.open("r+b")
        if scanned.tail_problem:
            warn_tail(path, scanned, "resume cuts off")
        f.truncate(scanned.good_end)
        f.seek(scanned.good_end)
        writer = cls(f, path, **kw)
        writer.sync()
        return writer

    def write(self, kind: bytes, payload: bytes) -> None:
        self._f.write(frame(kind, payload))
        self._f.flush()
        if time.monotonic() - self._last_sync >= self.fsync_interval:
            self.sync()

    def sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._last_sync = time.monotonic()

    def close(self) -> None:
        if not self._f.closed:
            self.sync()
            self._f.close()

    def abandon(self) -> None:
        """Close after a failed write (a full disk) without a second error: the buffered tail
        cannot be written either; what reached the file is kept (a resume cuts a torn tail)."""
        with contextlib.suppress(OSError):
            self._f.close()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
            return
        try:
            self.close()  # Ctrl-C or a worker's error: what was collected is synced as ever
        except OSError:
            self.abandon()
