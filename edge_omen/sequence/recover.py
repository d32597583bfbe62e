"""Rewrite a torn or damaged sequence as a complete, indexed MCAP file, saying what was lost."""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import Writer

from .. import durable
from ..errors import InputMissing, OutputError
from . import format as fmt
from .reader import SequenceReader
from .scan import LostChunk, ScanState, scan


@dataclass
class RecoveryReport:
    source: str
    output: str
    was_complete: bool
    messages: int = 0
    keyframes: int = 0
    last_keyframe_ns: int | None = None
    data_end_seen: bool = False  # every data record was present; at most the summary was missing
    bytes_lost: int = 0  # unreadable bytes at the torn tail
    torn_record: str | None = None  # the kind of record the tail cut through (CHUNK: its messages are gone)
    tail_problem: str | None = None
    length_corrupt: bool = False  # the tail is unreadable because a record's length is corrupt, not cut off
    lost_chunks: list[LostChunk] = field(default_factory=list)
    orphan_messages: int = 0  # messages whose channel record was lost with a corrupt chunk
    topics: dict[str, int] = field(default_factory=dict)

    @property
    def lost_anything(self) -> bool:
        return not self.data_end_seen or bool(self.lost_chunks or self.orphan_messages)


def default_output(src: Path) -> Path:
    """NAME.mcap.part -> NAME.mcap; NAME.mcap -> NAME.recovered.mcap."""
    if src.name.endswith(".mcap" + fmt.PART_SUFFIX):
        return src.with_name(src.name[: -len(fmt.PART_SUFFIX)])
    return src.with_name(src.stem + ".recovered.mcap")


def recover(src: str | os.PathLike[str], out: str | os.PathLike[str] | None = None, *,
            overwrite: bool = False) -> RecoveryReport:
    """Salvage every complete chunk of `src` into `out` (written atomically; `src` is left as it is;
    an existing `out` only with `overwrite`)."""
    src = Path(src)
    if not src.exists():
        raise InputMissing(src, "sequence file")
    SequenceReader(src)  # refuses files that are not sequences, or of an unknown format version
    dst = Path(out) if out is not None else default_output(src)
    if dst.resolve() == src.resolve():
        raise OutputError(f"recovery output {dst} is the input itself", "choose another --out")
    if dst.exists() and not overwrite:
        raise OutputError(f"recovery output {dst} already exists", "choose another --out, or pass --overwrite")
    tmp = dst.with_name(f".{dst.name}.recovering")
    size = src.stat().st_size
    state = ScanState(size)
    report = RecoveryReport(source=str(src), output=str(dst), was_complete=False)
    topics: Counter[str] = Counter()
    try:
        with open(src, "rb") as f, open(tmp, "wb") as o:
            w = Writer(o)
            started = False
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            channel_topics: dict[int, str] = {}
            for record in scan(f, size, state, where=src, skip_corrupt=True):
                if isinstance(record, Header) and not started:
                    w.start(profile=record.profile, library=record.library)
                    started = True
                elif isinstance(record, Metadata):
                    w.add_metadata(record.name, record.metadata)
                elif isinstance(record, Attachment):
                    w.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                     record.data)
                elif isinstance(record, Schema) and record.id not in schema_ids:
                    schema_ids[record.id] = w.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel) and record.id not in channel_ids:
                    channel_ids[record.id] = w.register_channel(record.topic, record.message_encoding,
                                                                schema_ids.get(record.schema_id, 0),
                                                                dict(record.metadata))
                    channel_topics[record.id] = record.topic
                elif isinstance(record, Message):
                    if record.channel_id not in channel_ids:
                        report.orphan_messages += 1
                        continue
                    w.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                  record.publish_time, record.sequence)
                    topic = channel_topics[record.channel_id]
                    topics[topic] += 1
                    if topic == "/keyframe":
                        report.keyframes += 1
                        report.last_keyframe_ns = record.log_time
            w.finish()
            durable.fsync_file(o)
        durable.durable_replace(tmp, dst)
    except OSError as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise durable.os_error(e, dst) from e
    report.was_complete = state.complete
    report.data_end_seen = state.data_end_seen
    report.bytes_lost = state.bytes_lost
    report.torn_record = state.torn_record
    report.tail_problem = state.tail_problem
    report.length_corrupt = state.length_corrupt
    report.lost_chunks = state.lost_chunks
    report.messages = sum(topics.values())
    report.topics = dict(sorted(topics.items()))
    return report
