"""Writing bags of the schema in ``docs/bag_schema.md``: :class:`BagWriter`, and what a bag holds besides its
messages (:func:`read_extras`, :class:`BagExtras`) so that a derived bag can carry it over."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any, NamedTuple

from .atomic import Staged, is_replaceable_bag
from .bag_read import typestore as shared_typestore  # (the name `typestore` is BagWriter's argument)

__all__ = ["BagWriter", "BagExtras", "read_extras"]


class BagWriter:
    """Write a bag: a bare MCAP file if ``path`` ends in ``.mcap``, else a rosbag2 directory (mcap storage).

    Use as a context manager; on an exception the partial output is removed. The bag is written in a hidden
    staging directory next to ``path`` and moved into place by :meth:`close` (:class:`lie_estimation.io.atomic.Staged`),
    so ``path`` never holds a half-written bag. ``overwrite`` replaces an existing ``.mcap`` file or a rosbag2
    directory holding only its own files, never a directory of other files (FileExistsError / IsADirectoryError).
    Output is deterministic: the same messages in the same order give the same bytes (chunks of 1 MiB, zstd at its
    default level, or none).
    """

    def __init__(
        self, path: str | os.PathLike, *, compression: str = "zstd", overwrite: bool = False, typestore: Any = None
    ) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        self.path = Path(path)
        if compression not in ("zstd", "none"):
            raise ValueError(f"compression must be 'zstd' or 'none', got {compression!r}")
        if os.path.lexists(self.path):
            if not overwrite:
                raise FileExistsError(f"{self.path} exists (pass overwrite=True / --force to replace it)")
            ok, why = is_replaceable_bag(self.path)
            if not ok:
                raise IsADirectoryError(f"{self.path} {why}; not replaced")
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"directory of {self.path} does not exist")
        self.bare = self.path.suffix == ".mcap"
        self._store = typestore if typestore is not None else shared_typestore()
        stem = self.path.stem if self.bare else self.path.name
        self._stage = Staged(self.path, bag=True, overwrite=overwrite)
        self._attachments: list[Any] = []
        self._metadata: list[tuple[str, dict[str, str]]] = []
        try:
            self._writer = Writer(self._stage.dir / stem, version=9, storage_plugin=StoragePlugin.MCAP)
            self._compression = compression
            if compression == "zstd":
                self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            self._writer.open()
        except BaseException as err:
            self._stage.discard()
            if isinstance(err, OSError):
                raise self._stage._error(err) from None
            raise
        self._connections: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        """Messages written per topic."""

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
            return
        self.abort()
        if isinstance(exc, OSError) and self._stage._ours(exc):  # a write failed: name the bag, not a temp file
            raise self._stage._error(exc) from None

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare a topic; topics are otherwise added on their first write (the order fixes the channel ids)."""
        conn = self._connections.get(topic)
        if conn is not None:
            if conn.msgtype != msgtype:
                raise ValueError(f"topic {topic} already has type {conn.msgtype}, not {msgtype}")
            return
        self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=self._store)
        self.counts[topic] = 0

    def set_custom_data(self, key: str, value: str) -> None:
        """Store a string in the bag metadata's custom_data (rosbag2 metadata; also inside a bare .mcap)."""
        self._writer.set_custom_data(key, value)

    def add_attachment(self, attachment: Any) -> None:
        """Store an MCAP attachment (an ``mcap.records.Attachment``, e.g. from :func:`read_extras`)."""
        self._attachments.append(attachment)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Store an MCAP metadata record (``rosbag2`` is the writer's own and cannot be given)."""
        if name == "rosbag2":
            raise ValueError("the 'rosbag2' metadata record is written by the writer; use set_custom_data")
        self._metadata.append((name, dict(data)))

    def copy_extras(self, extras: "BagExtras") -> None:
        """Copy what :func:`read_extras` found in another bag: custom_data, metadata records, attachments."""
        for k, v in extras.custom_data.items():
            self.set_custom_data(k, v)
        for name, data in extras.metadata:
            self.add_metadata(name, data)
        for a in extras.attachments:
            self.add_attachment(a)

    def write_raw(self, topic: str, log_time_ns: int, data: bytes | memoryview, msgtype: str) -> None:
        """Write CDR bytes of ``msgtype`` on ``topic`` at log time ``log_time_ns``."""
        conn = self._connections.get(topic)
        if conn is None:
            self.add_topic(topic, msgtype)
            conn = self._connections[topic]
        elif conn.msgtype != msgtype:
            raise ValueError(f"topic {topic} has type {conn.msgtype}, not {msgtype}")
        self._writer.write(conn, int(log_time_ns), data)
        self.counts[topic] += 1

    def write(self, topic: str, log_time_ns: int, msg: Any, msgtype: str | None = None) -> None:
        """Serialise a rosbags message (type from ``msg.__msgtype__`` unless given) and write it."""
        msgtype = msgtype or msg.__msgtype__
        self.write_raw(topic, log_time_ns, self._store.serialize_cdr(msg, msgtype), msgtype)

    def close(self) -> None:
        """Finish the file (index, summary, metadata) and move it into place."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        try:
            writer.close()
            mcap = writer.path / f"{writer.path.name}.mcap"
            if self._attachments or self._metadata:
                _add_mcap_records(mcap, self._metadata, self._attachments, self._compression)
            self._stage.commit(mcap if self.bare else writer.path)
        except BaseException as err:
            self._stage.discard()
            if isinstance(err, OSError):
                raise self._stage._error(err) from None
            raise

    def abort(self) -> None:
        """Discard everything written."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            try:
                with contextlib.suppress(OSError):  # e.g. the flush of a full disk: it is all discarded anyway
                    writer.abort()
            finally:
                self._stage.discard()


class BagExtras(NamedTuple):
    """What a bag holds besides messages: rosbag2 ``custom_data``, MCAP metadata records and attachments."""

    custom_data: dict[str, str]
    metadata: list[tuple[str, dict[str, str]]]
    """MCAP metadata records other than ``rosbag2`` (the rosbag2 metadata itself), as (name, data)."""
    attachments: list[Any]
    """``mcap.records.Attachment`` records."""


def _storage_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path] if path.suffix == ".mcap" else []
    meta = path / "metadata.yaml"
    if meta.is_file():
        import yaml

        info = yaml.safe_load(meta.read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
        return [path / Path(str(f)).name for f in info["relative_file_paths"] if str(f).endswith(".mcap")]
    return sorted(path.glob("*.mcap"))


def read_extras(path: str | os.PathLike) -> BagExtras:
    """The custom_data, MCAP metadata records and attachments of a bag (to copy them into a derived bag).

    custom_data comes from ``metadata.yaml`` of a rosbag2 directory, or from the ``rosbag2`` metadata record
    inside a bare ``.mcap``. A file without a summary (a killed recording) is scanned from the start; whatever
    cannot be read is left out.
    """
    import yaml
    from mcap.reader import make_reader
    from mcap.records import Attachment
    from mcap.records import Metadata as McapMetadata
    from mcap.stream_reader import StreamReader

    p = Path(path)
    custom: dict[str, str] = {}
    records: list[tuple[str, dict[str, str]]] = []
    attachments: list[Any] = []
    try:
        files = _storage_files(p)
        if p.is_dir() and (p / "metadata.yaml").is_file():
            info = yaml.safe_load((p / "metadata.yaml").read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
            custom.update({str(k): str(v) for k, v in (info.get("custom_data") or {}).items()})
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{p}: cannot read bag metadata: {err}") from None
    for f in files:
        got_meta: list[Any] = []
        got_att: list[Any] = []
        try:
            with open(f, "rb") as stream:
                try:
                    reader = make_reader(stream)
                    got_meta = list(reader.iter_metadata())
                    got_att = list(reader.iter_attachments())
                except Exception:  # no valid summary (a killed recording): scan the records that are there
                    got_meta, got_att = [], []
                    stream.seek(0)
                    with contextlib.suppress(Exception):
                        for rec in StreamReader(stream).records:
                            if isinstance(rec, Attachment):
                                got_att.append(rec)
                            elif isinstance(rec, McapMetadata):
                                got_meta.append(rec)
        except OSError as err:
            raise ValueError(f"{f}: cannot read bag: {err}") from None
        for m in got_meta:
            if m.name == "rosbag2":
                if p.is_file():
                    try:
                        info = yaml.safe_load(m.metadata.get("serialized_metadata", "")) or {}
                        custom.update({str(k): str(v) for k, v in (info.get("custom_data") or {}).items()})
                    except (yaml.YAMLError, AttributeError):
                        pass
            else:
                records.append((m.name, dict(m.metadata)))
        attachments.extend(got_att)
    return BagExtras(custom, records, attachments)


def _add_mcap_records(path: Path, metadata: list[tuple[str, dict[str, str]]], attachments: list[Any],
                      compression: str) -> None:
    """Rewrite the MCAP file ``path`` (as rosbags wrote it) with extra metadata records and attachments.

    rosbags writes neither; the file is copied record by record through the ``mcap`` writer, which indexes them.
    """
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    tmp = path.with_name(path.name + ".tmp")
    with open(path, "rb") as fin, open(tmp, "wb") as fout:
        reader = make_reader(fin)
        header = reader.get_header()
        summary = reader.get_summary()
        w = Writer(fout, chunk_size=1 << 20,
                   compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE)
        w.start(profile=header.profile, library=header.library)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        if summary is not None:
            for sid, s in sorted(summary.schemas.items()):
                schema_ids[sid] = w.register_schema(s.name, s.encoding, s.data)
            for cid, c in sorted(summary.channels.items()):
                channel_ids[cid] = w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                                      dict(c.metadata))
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in channel_ids:
                if schema is not None and schema.id not in schema_ids:
                    schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                channel_ids[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schema_ids.get(channel.schema_id, 0),
                    dict(channel.metadata))
            w.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time,
                          message.sequence)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for name, data in metadata:
            w.add_metadata(name, data)
        for a in attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.finish()
    os.replace(tmp, path)
