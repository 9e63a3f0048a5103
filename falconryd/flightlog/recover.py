"""`falconryd log recover FILE`: a torn or unfinished flight log rewritten as a finished MCAP.

A log whose writer died before closing it (SIGKILL, power loss, a full disk,
or a recorder older than the always-closed file of `recorder._TailedFile`)
may end in a torn record, which the standard `mcap` reader refuses. This
reads every record up to the tear — the same way `reader.load_log` does —
and writes them, with their schemas, channels and metadata, into a new file
with a full summary, so any MCAP tool opens it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import InvalidMagic
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from falconryd.flightlog.reader import LogError


@dataclass(frozen=True)
class Recovered:
    """What `recover` kept: messages written, and where and why the source ended."""

    path: Path
    messages: int
    torn: str | None  # None: the source ended cleanly


def recover(src: str | Path, dst: str | Path) -> Recovered:
    """Copy every readable record of `src` into a finished MCAP at `dst` (not overwritten)."""
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise LogError(f"flight log not found: {src}")
    if dst.exists():
        raise LogError(f"{dst} exists: not overwritten (give another --out)")
    torn: str | None = None
    count = 0
    with src.open("rb") as fin, dst.open("wb") as fout:
        writer: Writer | None = None
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        channels: dict[int, Channel] = {}
        records = StreamReader(fin, validate_crcs=True).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except InvalidMagic:
                raise LogError(f"{src}: not an MCAP flight log (bad magic)") from None
            except Exception as exc:  # the tear: any decoder may fail on it
                if writer is None:
                    raise LogError(f"{src}: not a readable MCAP file ({exc})") from None
                torn = f"{type(exc).__name__}: {exc}".rstrip(": ")
                break
            if isinstance(rec, Header):
                writer = Writer(fout, compression=CompressionType.ZSTD)
                writer.start(profile=rec.profile, library=rec.library)
            elif writer is None:
                continue
            elif isinstance(rec, Schema):
                schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
                channel_ids[rec.id] = writer.register_channel(
                    rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                    dict(rec.metadata),
                )  # fmt: skip
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                writer.add_message(
                    channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time,
                    rec.sequence,
                )  # fmt: skip
                count += 1
        if writer is None:
            raise LogError(f"{src}: no MCAP header")
        writer.finish()
    return Recovered(dst, count, torn)
