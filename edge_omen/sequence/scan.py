"""Walk an MCAP file record by record, surviving a torn tail.

mcap's own readers return nothing from a truncated file (they read the footer first, or sort first).
This scanner reads front to back, checks that every record fits in the file before parsing it, checks
chunk CRCs, and stops cleanly at a torn tail, remembering how far the good data reached.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass, field
from typing import BinaryIO, Iterator

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header,
                          McapRecord, Message, MessageIndex, Metadata, MetadataIndex, Schema, Statistics,
                          SummaryOffset)
from mcap.stream_reader import breakup_chunk

from ..errors import BadInput

MAGIC = b"\x89MCAP0\r\n"

_PARSERS = {
    Opcode.HEADER: Header.read, Opcode.FOOTER: Footer.read, Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read, Opcode.CHUNK: Chunk.read, Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read, Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read, Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA: Metadata.read, Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read, Opcode.DATA_END: DataEnd.read,
}


@dataclass(frozen=True)
class LostChunk:
    offset: int
    length: int
    start_ns: int
    end_ns: int
    reason: str


@dataclass
class ScanState:
    """What a scan found out about the file's integrity (final once the iterator is exhausted)."""

    file_size: int
    complete: bool = False  # the footer and closing magic were read
    good_bytes: int = 0  # offset just after the last record that parsed
    data_end_seen: bool = False  # every data record is present (only the summary may be missing)
    tail_problem: str | None = None  # why the scan stopped before the footer
    torn_record: str | None = None  # the kind of record the tail cut through, when known
    length_corrupt: bool = False  # the scan stopped at a corrupt record length, not at a cut-off end
    lost_chunks: list[LostChunk] = field(default_factory=list)  # corrupt chunks skipped

    @property
    def bytes_lost(self) -> int:
        return self.file_size - self.good_bytes if not self.complete else 0


def scan(f: BinaryIO, file_size: int, state: ScanState, *, where: object, skip_corrupt: bool = False
         ) -> Iterator[McapRecord]:
    """Yield every record (chunks opened into their inner records) until the footer or a torn tail.

    A record that fits in the file but does not parse, or a chunk whose CRC fails, is corruption: it
    raises BadInput, or with `skip_corrupt` is recorded in `state.lost_chunks` and skipped.
    """
    if f.read(len(MAGIC)) != MAGIC:
        raise BadInput(f"{where} is not an MCAP file (bad magic)", "is this a sequence file?")
    state.good_bytes = len(MAGIC)
    while True:
        start = f.tell()
        head = f.read(9)
        if len(head) < 9:
            state.tail_problem = ("file ends without a footer" if not head else
                                  f"torn record header at byte {start}")
            return
        opcode, length = struct.unpack("<BQ", head)
        if start + 9 + length > file_size:
            closed = _ends_with_magic(f, file_size)  # a cut-off file ends so by chance only
            if closed and not skip_corrupt:
                raise BadInput(f"{where} is damaged: the record at byte {start} ({_opname(opcode)}) claims "
                               f"{length} bytes, past the end of the file at byte {file_size}, yet the file ends "
                               "with MCAP's closing magic, so it was not cut off: that record's length is corrupt",
                               "run `edge-omen seq recover` to salvage what comes before it")
            state.torn_record = _opname(opcode)
            state.length_corrupt = closed
            state.tail_problem = (f"record at byte {start} ({_opname(opcode)}, {length} bytes) is cut off "
                                  f"by the end of the file at byte {file_size}" if not closed else
                                  f"record at byte {start} ({_opname(opcode)}) claims {length} bytes, past the end "
                                  f"of the file at byte {file_size}: a corrupt length (the file ends with its "
                                  "closing magic), nothing after it can be read")
            return
        body = f.read(length)
        parser = _PARSERS.get(opcode)  # type: ignore[call-overload]
        if parser is None and opcode != Opcode.MESSAGE:
            state.good_bytes = f.tell()
            continue  # unknown record types are skipped, as the spec says
        try:
            stream = ReadDataStream(io.BytesIO(body))
            record = Message.read(stream, length) if opcode == Opcode.MESSAGE else parser(stream)
        except (McapError, struct.error, UnicodeDecodeError, ValueError) as e:
            _corrupt(state, where, skip_corrupt, LostChunk(start, 9 + length, 0, 0,
                                                           f"{_opname(opcode)} record does not parse: {e}"))
            state.good_bytes = f.tell()
            continue
        state.good_bytes = f.tell()
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except (McapError, ValueError, struct.error, zstandard.ZstdError, UnicodeDecodeError) as e:
                _corrupt(state, where, skip_corrupt, LostChunk(start, 9 + length, record.message_start_time,
                                                               record.message_end_time, f"chunk is corrupt: {e}"))
                continue
            yield from inner
            continue
        if isinstance(record, DataEnd):
            state.data_end_seen = True
        yield record
        if isinstance(record, Footer):
            if f.read(len(MAGIC)) == MAGIC:
                state.complete = True
                state.good_bytes = f.tell()
            else:
                state.tail_problem = "closing magic missing after the footer"
            return


def _ends_with_magic(f: BinaryIO, file_size: int) -> bool:
    if file_size < 2 * len(MAGIC):
        return False
    f.seek(file_size - len(MAGIC))
    return f.read(len(MAGIC)) == MAGIC


def _corrupt(state: ScanState, where: object, skip: bool, lost: LostChunk) -> None:
    if not skip:
        raise BadInput(f"{where}: {lost.reason} (at byte {lost.offset})",
                       "run `edge-omen seq recover` to salvage the rest")
    state.lost_chunks.append(lost)


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"opcode 0x{opcode:02x}"
