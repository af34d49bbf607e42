"""Reading the bags of the schema in ``docs/bag_schema.md`` (rosbags, ROS 2 Jazzy typestore).

Every tool that takes a bag goes through :func:`open_bag`, which accepts a rosbag2 directory (``metadata.yaml`` +
storage files, as ``ros2 bag record`` writes it) or a bare ``.mcap`` file, and also an MCAP file that was never
closed (read by :class:`lie_estimation.io.mcap_salvage.SalvageReader`). Users import these names from
:mod:`lie_estimation.io.bagio`.
"""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

from .mcap_salvage import SalvageReader
from .messages import MessageError, jazzy_typestore

__all__ = ["typestore", "TopicInfo", "RawMessage", "Message", "Bag", "open_bag"]

_log = logging.getLogger("lie_estimation.io.bagio")  # the name users know (open_bag's docstring)
_warned: set = set()


def typestore() -> Any:
    """The shared rosbags ROS 2 Jazzy typestore (do not register types into it; use a copy)."""
    return jazzy_typestore()


class TopicInfo(NamedTuple):
    """A topic of a bag: its message type and how many messages it holds."""

    name: str
    msgtype: str
    count: int


class RawMessage(NamedTuple):
    """One message as stored: CDR bytes, not deserialised."""

    topic: str
    log_time_ns: int
    msgtype: str
    data: bytes


class Message(NamedTuple):
    """One deserialised message (a rosbags dataclass)."""

    topic: str
    log_time_ns: int
    msgtype: str
    msg: Any


# Errors rosbags and the storage layers raise on damaged files; mapped to one ValueError naming the bag.
def _read_errors() -> tuple[type[BaseException], ...]:
    from rosbags.rosbag2 import ReaderError

    return (ReaderError, struct.error, EOFError, ValueError, KeyError, IndexError, AssertionError, OSError)


class Bag:
    """An open bag (from :func:`open_bag`); use it as a context manager or call :meth:`close`."""

    def __init__(self, path: Path, reader: Any) -> None:
        self.path = path
        self._reader = reader
        self._typestore = typestore()
        self._own_store = False
        conns: dict[str, list[Any]] = {}
        for c in reader.connections:
            conns.setdefault(c.topic, []).append(c)
        self._connections = conns
        self.topics: dict[str, TopicInfo] = {}
        """Topic name -> :class:`TopicInfo` (a topic recorded with several types reports the first)."""
        for name, cs in sorted(conns.items()):
            self.topics[name] = TopicInfo(name, cs[0].msgtype, sum(c.msgcount for c in cs))
        self.message_count: int = int(reader.message_count)
        self.start_ns: int = int(reader.start_time) if self.message_count else 0
        """Log time of the first message (0 for an empty bag)."""
        self.end_ns: int = int(reader.end_time) - 1 if self.message_count else 0
        """Log time of the last message."""
        self.truncation: str | None = None
        """For an MCAP file that was not closed (read up to its last complete record, :func:`open_bag`): how many
        messages were read and how many bytes were not; None for a complete bag."""

    def __enter__(self) -> "Bag":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Release the files; idempotent."""
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __repr__(self) -> str:
        return f"Bag({str(self.path)!r}, {self.message_count} messages, topics {list(self.topics)})"

    def _selected(self, topics: Iterable[str] | None) -> list[Any]:
        if self._reader is None:
            raise ValueError(f"{self.path}: bag is closed")
        if topics is None:
            return [c for cs in self._connections.values() for c in cs]
        if isinstance(topics, str):
            topics = [topics]
        return [c for t in topics for c in self._connections.get(t, ())]

    def raw(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[RawMessage]:
        """Messages of ``topics`` (all if None) in log-time order, in [start_ns, stop_ns), as CDR bytes."""
        conns = self._selected(topics)
        if not conns:
            return
        errors = _read_errors()
        new = tuple.__new__  # a NamedTuple's own constructor costs twice as much per message
        try:
            for c, t, data in self._reader.messages(conns, start_ns, stop_ns):
                yield new(RawMessage, (c.topic, t, c.msgtype, data))
        except errors as err:
            raise ValueError(f"{self.path}: cannot read bag: {err}") from None

    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[Message]:
        """Like :meth:`raw`, with each message deserialised into a rosbags dataclass."""
        deserialize = self.deserialize
        for topic, t, msgtype, data in self.raw(topics, start_ns, stop_ns):
            yield Message(topic, t, msgtype, deserialize(data, msgtype))

    def deserialize(self, data: bytes, msgtype: str) -> Any:
        """CDR bytes of ``msgtype`` -> rosbags message; types unknown to Jazzy are taken from the bag."""
        store = self._typestore
        if msgtype not in store.types:
            store = self._register(msgtype)
        from rosbags.serde import SerdeError

        try:
            return store.deserialize_cdr(data, msgtype)
        except (SerdeError, struct.error, ValueError, IndexError, KeyError, AssertionError) as err:
            # SerdeError: rosbags' own (a sequence length past the end of a cut-short message, say)
            raise MessageError("bad_cdr", f"{msgtype}: {err}") from None

    def _register(self, msgtype: str) -> Any:
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import Stores, get_typestore, get_types_from_idl, get_types_from_msg

        if not self._own_store:
            self._typestore = get_typestore(Stores.ROS2_JAZZY)
            self._own_store = True
        conn = next((c for cs in self._connections.values() for c in cs if c.msgtype == msgtype), None)
        if conn is None or conn.msgdef.format == MessageDefinitionFormat.NONE:
            raise ValueError(f"{self.path}: no definition of message type {msgtype} in the bag")
        if conn.msgdef.format == MessageDefinitionFormat.MSG:
            types = get_types_from_msg(conn.msgdef.data, msgtype)
        else:
            sep = "=" * 80 + "\n"
            types = {}
            for part in conn.msgdef.data.split(sep):
                if part.startswith("IDL: "):
                    part = part.split("\n", 1)[1]
                if part.strip():
                    types.update(get_types_from_idl(part))
        self._typestore.register(types)
        return self._typestore


def open_bag(path: str | os.PathLike, quiet: bool = False) -> Bag:
    """Open a rosbag2 directory or a bare ``.mcap`` file for reading.

    Raises FileNotFoundError if ``path`` does not exist, ValueError (naming the path) if it is not a readable bag.
    A directory without ``metadata.yaml`` (a recording that was killed) is read if it holds exactly one .mcap.
    An MCAP file that was never closed (no summary or end magic: a killed recording, a partial copy) is read
    sequentially up to its last complete record; :attr:`Bag.truncation` then says how much was read and how many
    bytes were not, and the same line is logged once as a warning (``lie_estimation.io.bagio``) unless ``quiet``.
    """
    from rosbags.rosbag2 import Reader

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"bag not found: {p}")
    target = p
    if p.is_dir() and not (p / "metadata.yaml").exists():
        mcaps = sorted(p.glob("*.mcap"))
        if len(mcaps) != 1:
            raise ValueError(f"{p}: not a rosbag2 directory (no metadata.yaml, {len(mcaps)} .mcap files)")
        target = mcaps[0]
    elif p.is_file() and p.suffix not in (".mcap", ".db3"):
        raise ValueError(f"{p}: not a bag (expected a rosbag2 directory or a .mcap file)")
    errors = _read_errors()
    try:
        reader = Reader(target)
        reader.open()
    except FileNotFoundError as err:
        raise ValueError(f"{p}: cannot open bag: {err}") from None
    except errors as err:
        mcap_file = target if target.suffix == ".mcap" else None
        if mcap_file is None and target.is_dir():
            files = sorted(target.glob("*.mcap"))
            mcap_file = files[0] if len(files) == 1 else None
        salvage = None
        if mcap_file is not None and mcap_file.is_file():
            try:
                salvage = SalvageReader(mcap_file)
            except Exception:  # not an MCAP at all: the reader's own error says more
                salvage = None
        if salvage is None:
            raise ValueError(f"{p}: cannot open bag: {err}") from None
        bag = Bag(p, salvage)
        bag.truncation = (
            f"{p} is incomplete ({' '.join(str(err).split()).rstrip('.')}; a recording that was not closed?): read "
            f"{salvage.message_count} messages; the last {salvage.unread_bytes} of {salvage.size} bytes are an "
            "incomplete record" + (f" ({salvage.partial_messages} of the messages recovered from it)"
                                   if salvage.partial_messages else ", not read"))
        key = (str(mcap_file), salvage.size)
        if not quiet and key not in _warned:
            _warned.add(key)
            _log.warning("warning: %s", bag.truncation)
        return bag
    return Bag(p, reader)
