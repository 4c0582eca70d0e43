"""Framing checks for the salvage scan, and the search for the next intact chunk.

The scan (`rigd.record.reader`) walks a file record by record, each record's length
giving the next one's place. One damaged length (a flipped byte, a torn write) or a
stretch of garbage or zeros in the middle would end that walk, losing everything after
it. Past such damage the scan searches on for the next Chunk record that is whole:
framed consistently (`chunk_fields_fit`) and its content intact (`chunk_is_intact`: it
decompresses to its declared size, its CRC holds, its records tile it exactly), and
walks on from there. Chunks are the anchor because they hold the messages and carry a
CRC; a false match in image bytes would have to pass that CRC as well.

Chunk record (MCAP spec, op 0x06), after the opcode and the u64 record length:
message_start_time u64, message_end_time u64, uncompressed_size u64, uncompressed_crc
u32 (0: none), compression string (u32 length + "", "lz4" or "zstd"), records (u64
length + bytes), which end the record.

Speed: a 1 GB recording is mostly image bytes, where 0x06 is every 256th byte. The
search is one compiled pattern run by `re` in C over the memory-mapped file, matching
only the opcode with the fixed parts of the layout (both lengths under 4 GiB, a known
compression string); the few matches are checked in Python, the CRC last. The checks
read at most a chunk's first 53 bytes before its content (the scan passes them that
much of each record).
"""

from __future__ import annotations

import importlib
import mmap
import re
import struct
import zlib
from typing import Any, Final, TypeAlias

from mcap.opcode import Opcode

#: what the checks read: the memory-mapped file (the search), or the first bytes of one
#: record (the scan's walk, which passes offsets into them)
Buffer: TypeAlias = bytes | mmap.mmap


def _optional_module(name: str) -> Any:
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


# mcap's own decompressors (lz4 comes with it; rigd writes no zstd, another writer's
# zstd chunks cannot be verified without zstandard and are no resync point then)
_lz4_frame: Any = _optional_module("lz4.frame")
_zstandard: Any = _optional_module("zstandard")

#: A longer record is garbage (and would exhaust memory): its length's high half is zero.
MAX_RECORD_BYTES: Final = 2**32 - 1
RECORD_HEADER: Final = struct.Struct("<BQ")  # opcode, record length
# opcode, record length, message start and end time, uncompressed size, CRC, compression
# string length
_CHUNK_HEAD: Final = struct.Struct("<BQQQQII")
_U64: Final = struct.Struct("<Q")
_MESSAGE_INDEX_HEAD: Final = struct.Struct("<HI")  # channel id, entries' byte length
_MESSAGE_INDEX_ENTRY_BYTES: Final = 16  # log time u64, offset u64
_COMPRESSIONS: Final = frozenset({b"", b"lz4", b"zstd"})

# What a chunk's first 49 to 53 bytes must look like, the variable fields as any bytes.
_CHUNK_PATTERN: Final = re.compile(
    rb"\x06.{4}\x00{4}"  # opcode; record length, little-endian, under 4 GiB
    rb".{28}"  # start and end time, uncompressed size, CRC
    rb"(?:\x00{4}|\x03\x00{3}lz4|\x04\x00{3}zstd)"  # the compression string
    rb".{4}\x00{4}",  # the records' length, under 4 GiB too
    re.DOTALL,
)


def is_record_opcode(opcode: int) -> bool:
    """0x01-0x0F are MCAP's records, 0x80-0xFF user records; anything else (often the
    zeros a crashed file system left) starts no record."""
    return 0x01 <= opcode <= 0x0F or opcode >= 0x80


def record_fits(buf: Buffer, opcode: int, start: int, end: int) -> bool:
    """True unless the record at `start`..`end` is one whose fields say it has another
    length: a chunk or a message index (the data section's bulk), checked exactly. Other
    records are taken as framed: the spec lets later versions append fields to them."""
    if opcode == Opcode.CHUNK:
        return chunk_fields_fit(buf, start, end)
    if opcode == Opcode.MESSAGE_INDEX:
        body = start + RECORD_HEADER.size
        if end - body < _MESSAGE_INDEX_HEAD.size:
            return False
        _, entries_bytes = _MESSAGE_INDEX_HEAD.unpack_from(buf, body)
        return (entries_bytes % _MESSAGE_INDEX_ENTRY_BYTES == 0
                and body + _MESSAGE_INDEX_HEAD.size + entries_bytes == end)
    return True


def _chunk_layout(buf: Buffer, start: int,
                  end: int) -> tuple[bytes, int, int, int] | None:
    """(compression, uncompressed size, CRC, records' offset) of a consistently framed
    chunk at `start`..`end`; None if its fields do not fit that length or make no sense."""
    if end - start < _CHUNK_HEAD.size + _U64.size:
        return None
    _, _, start_ns, end_ns, uncompressed_bytes, crc, name_bytes = \
        _CHUNK_HEAD.unpack_from(buf, start)
    if name_bytes > 4:  # the longest known compression is "zstd"
        return None
    name_at = start + _CHUNK_HEAD.size
    if end - name_at < name_bytes + _U64.size:
        return None
    compression = bytes(buf[name_at:name_at + name_bytes])
    if compression not in _COMPRESSIONS or start_ns > end_ns:
        return None
    (records_bytes,) = _U64.unpack_from(buf, name_at + name_bytes)
    records_at = name_at + name_bytes + _U64.size
    if records_at + records_bytes != end:
        return None
    if compression == b"" and uncompressed_bytes != records_bytes:
        return None
    return compression, uncompressed_bytes, crc, records_at


def chunk_fields_fit(buf: Buffer, start: int, end: int) -> bool:
    """True if the chunk record at `start`..`end` is framed consistently (see the module
    docstring): a cheap check of its first bytes, content not read."""
    return _chunk_layout(buf, start, end) is not None


def _decompress(compression: bytes, data: bytes, uncompressed_bytes: int) -> bytes | None:
    """The chunk's records; None if they cannot be had (corrupt, or no zstandard)."""
    if compression == b"":
        return data
    try:
        if compression == b"lz4" and _lz4_frame is not None:
            return bytes(_lz4_frame.decompress(data))
        if compression == b"zstd" and _zstandard is not None:
            return bytes(_zstandard.decompress(data, max_output_size=uncompressed_bytes))
    except Exception:  # any failure to decompress bytes found by a search: not a chunk
        return None
    return None


def _records_tile(records: bytes) -> bool:
    """True if `records` is a sequence of whole records, the last ending at its end."""
    pos, size = 0, len(records)
    while pos < size:
        if size - pos < RECORD_HEADER.size:
            return False
        opcode, length = RECORD_HEADER.unpack_from(records, pos)
        if not is_record_opcode(opcode):
            return False
        pos += RECORD_HEADER.size + length
    return pos == size


def chunk_is_intact(buf: Buffer, start: int, end: int) -> bool:
    """True if the chunk record at `start`..`end` is framed consistently and its content
    is whole: it decompresses to its declared size, its CRC (when it has one) holds, and
    its records tile it."""
    layout = _chunk_layout(buf, start, end)
    if layout is None:
        return False
    compression, uncompressed_bytes, crc, records_at = layout
    records = _decompress(compression, bytes(buf[records_at:end]), uncompressed_bytes)
    if records is None or len(records) != uncompressed_bytes:
        return False
    if crc != 0 and zlib.crc32(records) != crc:
        return False
    return _records_tile(records)


def next_intact_chunk(buf: Buffer, start: int, size: int) -> int | None:
    """Offset of the first intact chunk record (`chunk_is_intact`) at or after `start`
    in `buf[:size]`; None if there is none."""
    pos = start
    while True:
        found = _CHUNK_PATTERN.search(buf, pos, size)
        if found is None:
            return None
        at = found.start()
        (length,) = _U64.unpack_from(buf, at + 1)
        end = at + RECORD_HEADER.size + length
        if end <= size and chunk_is_intact(buf, at, end):
            return at
        pos = at + 1
