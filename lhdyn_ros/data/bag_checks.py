"""Checksums of bags: mcap CRC-32s through the ``mcap`` library, and ``.sha256`` files for the others.

- **mcap**: rosbags writes mcap files without CRCs. :func:`seal_mcap` copies every record of such a file
  through the ``mcap`` library's writer, which computes the chunk, data-section and summary CRC-32s.
  :func:`check_mcap` reads the file with the library's stream reader with ``validate_crcs``, which checks
  every chunk's CRC and the data section's (a zero CRC means "not computed", as the format says). The
  library does not check the *summary* CRC on read (it reads the summary only through the footer's
  offsets, for its index), so that one check stays here by hand: the 20-byte footer at the end of the
  file, its CRC over the summary section and the footer's own first fields.
- **sqlite3 and ROS 1 bags** carry no checksums; :class:`~lhdyn_ros.data.bag_write.BagWriter` puts a
  SHA-256 of each storage file beside it (``FILE.sha256``, sha256sum format), :func:`check_digest`
  compares it.

:func:`check_integrity` runs every check a bag's files allow before the bag is read; a mismatch is one
:class:`~lhdyn_ros.errors.DataError` naming the file.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

from ..errors import DataError
from ..files import file_sha256, write_atomic, write_text

MCAP_MAGIC = b"\x89MCAP0\r\n"
DIGEST_SUFFIX = ".sha256"
#: the footer record: opcode (1), length (8), summary start (8), summary offset start (8), summary CRC (4)
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4
_OP_FOOTER = 0x02
_DAMAGED = "the file is truncated or corrupt; re-record or re-copy it"


def storage_files(path: Path) -> list[Path]:
    """The files holding a bag's messages: the ``.bag`` itself, or the ``.mcap`` / ``.db3`` in a bag directory."""
    if path.is_file():
        return [path]
    return sorted(f for f in path.iterdir() if f.suffix in (".mcap", ".db3") and f.is_file())


def seal_mcap(path) -> None:
    """Rewrite an mcap file through the ``mcap`` library with every CRC-32 filled in (chunks, data
    section, summary), records and their order unchanged; the file is replaced atomically
    (:func:`lhdyn_ros.files.write_atomic`)."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    path = Path(path)

    def rewrite(tmp: Path) -> None:
        schemas: dict[int, int] = {0: 0}
        channels: dict[int, int] = {}
        with open(path, "rb") as src, open(tmp, "wb") as dst:
            out = Writer(dst, compression=CompressionType.NONE, enable_crcs=True, enable_data_crcs=True)
            for rec in StreamReader(src).records:
                if isinstance(rec, Header):
                    out.start(profile=rec.profile, library=rec.library)
                elif isinstance(rec, Schema):
                    schemas[rec.id] = out.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    channels[rec.id] = out.register_channel(rec.topic, rec.message_encoding,
                                                            schemas[rec.schema_id], rec.metadata)
                elif isinstance(rec, Message):
                    out.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time,
                                    rec.sequence)
                elif isinstance(rec, Metadata):
                    out.add_metadata(rec.name, rec.metadata)
                elif isinstance(rec, Attachment):
                    out.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            out.finish()

    write_atomic(path, rewrite)


def _summary_crc(fh, size: int, path) -> None:
    """The footer's summary CRC, checked by hand (the library does not on read)."""
    if size < 2 * len(MCAP_MAGIC) + _FOOTER_BYTES:
        raise ValueError("too short for an mcap file")
    footer_at = size - len(MCAP_MAGIC) - _FOOTER_BYTES
    fh.seek(footer_at)
    footer = fh.read(_FOOTER_BYTES)
    if footer[0] != _OP_FOOTER or struct.unpack_from("<Q", footer, 1)[0] != _FOOTER_BYTES - 9:
        raise ValueError("no mcap footer")
    summary_start, _, stored = struct.unpack_from("<QQI", footer, 9)
    if not summary_start or not stored:
        return
    if not len(MCAP_MAGIC) <= summary_start <= footer_at:
        raise ValueError("summary offset outside the file")
    fh.seek(summary_start)
    actual = zlib.crc32(fh.read(footer_at + _FOOTER_BYTES - 4 - summary_start))
    if actual != stored:
        raise DataError(f"CRC mismatch in the summary (stored {stored:08x}, data {actual:08x})", path, hint=_DAMAGED)


def check_mcap(path) -> None:
    """Verify every CRC-32 an mcap file carries; one DataError naming the file otherwise."""
    from mcap.records import Chunk, DataEnd
    from mcap.stream_reader import CRCValidationError, StreamReader

    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise DataError("empty mcap file", path, hint=_DAMAGED)
    try:
        with open(path, "rb") as fh:
            for _ in StreamReader(fh, validate_crcs=True, record_size_limit=size).records:
                pass
            _summary_crc(fh, size, path)
    except CRCValidationError as exc:
        rec = exc.record
        what = (f"chunk of messages {rec.message_start_time}..{rec.message_end_time} ns" if isinstance(rec, Chunk)
                else "data section" if isinstance(rec, DataEnd) else type(rec).__name__)
        raise DataError(f"CRC mismatch in the {what} (stored {exc.expected:08x}, data {exc.actual:08x})", path,
                        hint=_DAMAGED) from None
    except DataError:
        raise
    except Exception as exc:  # the library's and struct's errors on a damaged structure
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise DataError(f"corrupt mcap structure ({type(exc).__name__}{': ' + text if text else ''})", path,
                        hint=_DAMAGED) from None


def write_digest(path) -> Path:
    """Write ``PATH.sha256`` (sha256sum format) for a storage file; returns the digest file."""
    path = Path(path)
    return write_text(path.with_name(path.name + DIGEST_SUFFIX), f"{file_sha256(path)}  {path.name}\n")


def check_digest(path) -> None:
    """Compare a storage file with its ``PATH.sha256`` when there is one; DataError naming the file."""
    path = Path(path)
    side = path.with_name(path.name + DIGEST_SUFFIX)
    if not side.is_file():
        return
    try:
        stored = side.read_text(errors="replace").split()[0].lower()
    except (OSError, IndexError):
        stored = ""
    if len(stored) != 64 or stored != file_sha256(path):
        raise DataError(f"content does not match its checksum file {side.name}", path,
                        hint=f"the file is truncated or corrupt; re-record or re-copy it, or delete {side.name} "
                             "if the change is intended")


def check_integrity(path) -> None:
    """Every checksum a bag carries, verified before it is read: mcap CRCs and ``.sha256`` files."""
    for f in storage_files(Path(path)):
        check_digest(f)
        if f.suffix == ".mcap":
            check_mcap(f)
