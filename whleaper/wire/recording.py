"""Recordings of the stack's traffic: MCAP files that Foxglove (or any MCAP tool) opens as they are.

The four binary layouts of :mod:`whleaper.wire.messages` are already valid ROS 1 serialisations
(little-endian, packed, fixed-size arrays without a length prefix), so each binary key is written
as a ``ros1`` channel whose ``ros1msg`` schema is generated from its :class:`~whleaper.wire.messages.Layout`,
and each message's data is the payload exactly as it arrived: no re-encoding, cheap to write,
exact to replay. The JSON keys (events, ground truth) are ``json`` channels with a permissive
``jsonschema``; any other key under the robot's prefix is recorded schemaless
(``application/octet-stream``).

Topics are the keys without their ``whleaper/<robot id>/`` prefix (``state``, ``command``,
``teleop``, ``telemetry``, ``events``, ``sim/truth``, …). A payload on a binary key that is not a
message of that key's layout (wrong size, version or kind: junk) goes to ``<topic>/invalid``
(schemaless) and is counted, so the ``ros1`` channel stays decodable. A payload of the right
shape with a NaN in it stays on its channel (it is a valid ROS 1 message); :func:`read_messages`
reports the project decoder's error for it instead of a value.

Every message's MCAP ``log_time`` is the recorder's receive time [ns since the epoch]; its
``sequence`` is the sender's header seq for the binary channels. Metadata records: ``whleaper``
(robot id, protocol version, start time) and ``whleaper/recorder`` (the recorder's counters, each
value a JSON string).
"""

from __future__ import annotations

import json
import math
import os
import resource
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from whleaper.errors import InvalidInputError, WhleaperError
from whleaper.wire.messages import (
    COMMAND,
    HEADER,
    STATE,
    TELEMETRY,
    TELEOP,
    VERSION,
    Layout,
    decode_command,
    decode_json,
    decode_state,
    decode_telemetry,
    decode_teleop,
)

#: Binary topics: topic → (layout, schema name, project decoder).
BINARY_TOPICS: dict[str, tuple[Layout, str, object]] = {
    "state": (STATE, "whleaper/State", decode_state),
    "command": (COMMAND, "whleaper/Command", decode_command),
    "teleop": (TELEOP, "whleaper/Teleop", decode_teleop),
    "telemetry": (TELEMETRY, "whleaper/Telemetry", decode_telemetry),
}
INVALID_SUFFIX = "/invalid"
RAW_ENCODING = "application/octet-stream"
_ROS1_TYPES = {"B": "uint8", "H": "uint16", "I": "uint32"}
_SEQ = struct.Struct("<I")
_CLIENT_ID = struct.Struct("<I")
_TELEOP_CLIENT_OFFSET = TELEOP.int_offset  # teleop's first int: client_id (each client has its own seq)
SEQ_MODULO = 1 << 32


class RecordingError(WhleaperError):
    """A file is not a recording this module can read (not MCAP, or truncated)."""


class RecordingStopped(RecordingError):
    """The recording ended early: no room left on the disk or under the file size limit (the file
    finished, with its summary), or a write failed (the file cut back to its last whole record)."""


#: Room kept for the summary: a recording whose next chunk and summary would not fit on the disk
#: (or under the process's file size limit) ends before, finished, instead of failing half-written.
SUMMARY_RESERVE_BYTES = 256 << 10
#: The room left is checked every this many payload bytes.
ROOM_CHECK_BYTES = 64 << 10


class _RecordFile:
    """The file under the MCAP writer, unbuffered: each write (a whole record group) lands whole
    or not at all. On an error the file is cut back to where that write began, so it ends at a
    whole record."""

    def __init__(self, path: Path):
        self._f = open(path, "wb", buffering=0)

    def write(self, data) -> int:
        start, view, done = self._f.tell(), memoryview(data), 0
        try:
            while done < len(view):
                done += self._f.write(view[done:])
        except OSError:
            try:
                self._f.truncate(start)
                self._f.seek(start)
            except OSError:
                pass
            raise
        return done

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        pass

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        self._f.close()


def _json_schema(title: str, description: str, properties: dict[str, tuple[str, str]]) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description,
            "type": "object", "additionalProperties": True,
            "properties": {name: {"type": typ, "description": doc} for name, (typ, doc) in properties.items()}}


#: JSON topics: topic → (schema name, JSON schema). Permissive: the fields listed are documented,
#: others are allowed.
JSON_TOPICS: dict[str, tuple[str, dict]] = {
    "events": ("whleaper/Event", _json_schema("whleaper event", "an event of any service", {
        "source": ("string", "the service that sent it"), "kind": ("string", "what happened (mode, watchdog, …)"),
        "message": ("string", "for a person"), "t_s": ("number", "robot time [s], where the source knows it")})),
    "sim/truth": ("whleaper/SimTruth", _json_schema("simulator ground truth", "100 Hz, while someone listens", {
        "t_s": ("number", "simulated time [s]"), "base_position_m": ("array", "base link position x, y, z [m]"),
        "base_rpy_rad": ("array", "base roll, pitch, yaw [rad]"),
        "base_velocity_m_s": ("array", "base linear velocity [m/s]"),
        "base_angular_velocity_rad_s": ("array", "base angular velocity [rad/s]"),
        "forward_speed_m_s": ("number", "wheel centre speed along the base x axis [m/s]"),
        "wheel_centre_m": ("array", "midpoint of the wheel centres [m]"),
        "wheel_centre_velocity_m_s": ("array", "its velocity [m/s]"),
        "wheel_centres_m": ("array", "left and right wheel centres [m]"),
        "wheel_contacts_m": ("array", "each wheel's lowest point [m]"),
        "obstacle_contacts": ("integer", "contact points with obstacles"),
        "q_rad": ("array", "joint positions [rad]"), "held": ("boolean", "base held by the support"),
        "locked": ("array", "locked joints")})),
}


def ros1_schema(layout: Layout) -> str:
    """The ``ros1msg`` definition whose ROS 1 serialisation is exactly ``layout``'s bytes: the
    header fields, then every float field (``float64``), then the integer fields; a field with a
    count above 1 is a fixed-size array. Units and meanings are kept as comments."""
    lines = [f"# whleaper {layout.title} message (protocol version {VERSION}, kind {int(layout.kind)}, "
             f"{layout.size} bytes); flags: {layout.flags_doc}",
             "uint8 version  # protocol version", "uint8 kind  # message kind", "uint16 flags  # bits, see above",
             "uint32 seq  # sender's sequence number", "float64 t_s  # [s] robot time"]
    fields = [(f, "float64") for f in layout.floats] + [(f, _ROS1_TYPES[code]) for f, code in layout.ints]
    for f, typ in fields:
        array = f"[{f.count}]" if f.count > 1 else ""
        doc = f.doc.replace("#", "no.")
        lines.append(f"{typ}{array} {f.name}  # [{f.unit}] {doc}")
    return "\n".join(lines) + "\n"


def topic_of(key: str, robot_id: str) -> str | None:
    """The topic of ``key`` (the key without ``whleaper/<robot_id>/``), None if not under it."""
    prefix = f"whleaper/{robot_id}/"
    return key[len(prefix):] if key.startswith(prefix) and len(key) > len(prefix) else None


def key_of(topic: str, robot_id: str) -> str:
    """The key ``topic`` is published on for ``robot_id``."""
    return f"whleaper/{robot_id}/{topic}"


def payload_fits(layout: Layout, payload: bytes) -> bool:
    """Whether ``payload`` is a message of ``layout`` in its framing: size, version and kind (the
    values themselves are not checked: a NaN is still a valid ROS 1 float64)."""
    return len(payload) == layout.size and payload[0] == VERSION and payload[1] == layout.kind


def sender_seq(topic: str, payload: bytes) -> tuple[int, int] | None:
    """(sender, seq) of a binary message: the header seq, and the sender it counts for (teleop:
    its client id, each client numbers its own messages; otherwise 0). None for other topics."""
    if topic not in BINARY_TOPICS or len(payload) < HEADER.size:
        return None
    sender = _CLIENT_ID.unpack_from(payload, _TELEOP_CLIENT_OFFSET)[0] if topic == "teleop" and len(payload) == TELEOP.size else 0
    return sender, _SEQ.unpack_from(payload, 4)[0]


@dataclass
class SeqTracker:
    """Gaps in one channel's header seqs (per sender), mod 2^32: ``missing`` = seqs skipped,
    ``repeated`` = the same seq again (a client that does not number its messages), ``backwards``
    = a seq older than the last (a restarted sender, or reordering)."""

    messages: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    missing: int = 0
    repeated: int = 0
    backwards: int = 0
    _last: dict[int, int] = field(default_factory=dict, repr=False)

    def add(self, sender: int, seq: int) -> None:
        self.messages += 1
        if self.first_seq is None:
            self.first_seq = seq
        self.last_seq = seq
        last = self._last.get(sender)
        self._last[sender] = seq
        if last is None:
            return
        step = (seq - last) % SEQ_MODULO
        if step == 0:
            self.repeated += 1
        elif step >= SEQ_MODULO // 2:
            self.backwards += 1
        else:
            self.missing += step - 1

    @property
    def senders(self) -> int:
        return len(self._last)


@dataclass
class ChannelCounts:
    """What a writer wrote on one topic."""

    messages: int = 0
    bytes: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    seq: SeqTracker | None = None

    def as_dict(self) -> dict:
        out = {"messages": self.messages, "bytes": self.bytes}
        if self.seq is not None:
            out.update(first_seq=self.seq.first_seq, last_seq=self.seq.last_seq, missing=self.seq.missing,
                       repeated=self.seq.repeated, backwards=self.seq.backwards)
        return out


class RecordingWriter:
    """Writes received payloads into an MCAP file (zstd chunks): ``write(key, payload, t_ns)``
    per message, :meth:`finish` once (it adds the counters as metadata and writes the index).

    Into a file of its own (``output`` a path) it keeps room for the summary: when the disk or the
    process's file size limit (``RLIMIT_FSIZE``) would not hold the next chunk and the summary, the
    recording ends there, finished (:meth:`write` raises :class:`RecordingStopped` once, then counts
    the messages it no longer records in :attr:`not_recorded`). A write that fails anyway (an I/O
    error) stops it too, the file cut back to its last whole record.

    Not thread-safe: one thread writes (the recorder's writer thread)."""

    def __init__(self, output: str | Path | IO[bytes], robot_id: str, chunk_size: int = 1 << 20,
                 metadata: dict[str, str] | None = None):
        from mcap.writer import CompressionType, Writer

        from whleaper.wire.keys import check_robot_id
        self.robot_id = check_robot_id(robot_id)
        self._own = not hasattr(output, "write")
        self._file = _RecordFile(Path(output)) if self._own else output
        self.path = Path(output) if self._own else None
        self.chunk_size = chunk_size
        self.stopped: str | None = None  # why the recording ended early
        self.not_recorded = 0  # messages that came after it ended
        self._unchecked = ROOM_CHECK_BYTES  # the room is checked at the first message
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="whleaper")
        self._writer.add_metadata("whleaper", {"robot_id": robot_id, "protocol_version": str(VERSION),
                                               "key_prefix": f"whleaper/{robot_id}/", **(metadata or {})})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, ChannelCounts] = {}
        self.invalid = 0  # payloads on a binary key that were not of its layout
        self.outside = 0  # keys not under the robot's prefix (not recorded)
        self.finished = False

    def _schema(self, name: str, encoding: str, data: str) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._writer.register_schema(name, encoding, data.encode())
        return sid

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        if topic in BINARY_TOPICS:
            layout, name, _ = BINARY_TOPICS[topic]
            sid, encoding = self._schema(name, "ros1msg", ros1_schema(layout)), "ros1"
            meta = {"layout": layout.title, "size": str(layout.size)}
        elif topic in JSON_TOPICS:
            name, schema = JSON_TOPICS[topic]
            sid, encoding, meta = self._schema(name, "jsonschema", json.dumps(schema)), "json", {}
        else:
            sid, encoding = 0, RAW_ENCODING
            base = topic[:-len(INVALID_SUFFIX)] if topic.endswith(INVALID_SUFFIX) else None
            meta = {"invalid_of": base} if base in BINARY_TOPICS else {}
        meta["key"] = key_of(self._key_topic(topic), self.robot_id)
        cid = self._channels[topic] = self._writer.register_channel(topic, encoding, sid, meta)
        self.counts[topic] = ChannelCounts(seq=SeqTracker() if topic in BINARY_TOPICS else None)
        return cid

    @staticmethod
    def _key_topic(topic: str) -> str:
        base = topic[:-len(INVALID_SUFFIX)] if topic.endswith(INVALID_SUFFIX) else None
        return base if base in BINARY_TOPICS else topic

    def room_bytes(self) -> float:
        """What this file may still grow by: the disk's free space for this user, and what the
        process's file size limit leaves (infinite for a stream given by the caller)."""
        if not self._own:
            return math.inf
        st = os.fstatvfs(self._file.fileno())
        room = float(st.f_bavail * st.f_frsize)
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY:
            room = min(room, float(limit - self._file.tell()))
        return room

    def _stop(self, reason: str, counters: dict | None = None) -> RecordingStopped:
        self.stopped = reason
        try:
            self.finish({"stopped": reason, **(counters or {})})
        except OSError as exc:  # no room even for the summary: the file ends at its last whole record
            self.stopped = f"{reason}; the summary could not be written either ({exc})"
            self._file.close()
        return RecordingStopped(self.stopped)

    def write(self, key: str, payload: bytes, log_time_ns: int) -> str | None:
        """Writes one received payload; returns its topic (None: not under this robot's prefix,
        or the recording has stopped)."""
        if self.stopped is not None:
            self.not_recorded += 1
            return None
        self._unchecked += len(payload)
        if self._unchecked >= ROOM_CHECK_BYTES:
            self._unchecked = 0
            room, needed = self.room_bytes(), 1.1 * self.chunk_size + ROOM_CHECK_BYTES + SUMMARY_RESERVE_BYTES
            if room < needed:
                self.not_recorded += 1
                raise self._stop(f"{room / 1e6:.2f} MB left on the disk or under the file size limit "
                                 f"(a chunk and the summary need {needed / 1e6:.2f} MB)")
        topic = topic_of(key, self.robot_id)
        if topic is None:
            self.outside += 1
            return None
        sequence = 0
        binary = BINARY_TOPICS.get(topic)
        if binary is not None:
            if payload_fits(binary[0], payload):
                sender, sequence = sender_seq(topic, payload)
            else:
                topic = topic + INVALID_SUFFIX
                self.invalid += 1
        cid = self._channel(topic)
        c = self.counts[topic]
        c.messages += 1
        c.bytes += len(payload)
        if c.first_ns is None:
            c.first_ns = log_time_ns
        c.last_ns = log_time_ns
        if c.seq is not None:
            c.seq.add(sender, sequence)
        else:
            sequence = c.messages & 0xFFFFFFFF
        try:
            self._writer.add_message(cid, log_time_ns, payload, log_time_ns, sequence)
        except OSError as exc:  # a chunk that did not land: the file ends at the record before it
            self.stopped = f"a write failed: {exc}; the file ends at its last whole record, without a summary"
            self.finished = True
            if self._own:
                self._file.close()
            raise RecordingStopped(self.stopped) from exc
        return topic

    def summary(self) -> dict:
        return {topic: c.as_dict() for topic, c in sorted(self.counts.items())}

    def finish(self, counters: dict | None = None) -> None:
        """Adds the ``whleaper/recorder`` metadata (per-channel counts, invalid payloads and
        ``counters``, e.g. the receive buffer's drops) and closes the file."""
        if self.finished:
            return
        self.finished = True
        record = {"channels": self.summary(), "invalid": self.invalid, "outside_prefix": self.outside,
                  **(counters or {})}
        self._writer.add_metadata("whleaper/recorder", {k: json.dumps(v) for k, v in record.items()})
        self._writer.finish()
        if self._own:
            self._file.close()


# --- reading ----------------------------------------------------------------------------------

@dataclass
class RecordedMessage:
    """One message of a recording: ``value`` decoded with the project's decoder (a dataclass of
    :mod:`whleaper.wire.messages`, a dict for telemetry and JSON), None with ``error`` set when the
    decoder rejected it, None without error on schemaless channels."""

    topic: str
    log_time_ns: int
    data: bytes
    value: object = None
    error: Exception | None = None

    @property
    def log_time_s(self) -> float:
        return self.log_time_ns * 1e-9


def _reader(f):
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    try:
        return make_reader(f)
    except (McapError, ValueError, EOFError, struct.error) as exc:
        raise RecordingError(f"not an MCAP file: {exc}") from None


def decode_payload(topic: str, data: bytes):
    """The project decoder's value for a payload of ``topic`` (None for schemaless topics); raises
    the decoder's :class:`~whleaper.errors.InvalidInputError`."""
    binary = BINARY_TOPICS.get(topic)
    if binary is not None:
        return binary[2](data)
    if topic in JSON_TOPICS:
        return decode_json(data, topic)
    return None


def read_messages(path: str | Path, topics: Iterable[str] | None = None, decode: bool = True) -> Iterator[RecordedMessage]:
    """Every message of the recording at ``path`` (or of ``topics``), in log-time order."""
    from mcap.exceptions import McapError
    with open(path, "rb") as f:
        reader = _reader(f)
        try:
            for _, channel, message in reader.iter_messages(topics=list(topics) if topics is not None else None):
                msg = RecordedMessage(channel.topic, message.log_time, message.data)
                if decode:
                    try:
                        msg.value = decode_payload(channel.topic, message.data)
                    except InvalidInputError as exc:
                        msg.error = exc
                yield msg
        except (McapError, EOFError, struct.error) as exc:
            raise RecordingError(f"{path}: {exc}") from None


def read_metadata(path: str | Path) -> dict[str, dict]:
    """The recording's metadata records: name → {key: value}; the ``whleaper/recorder`` values are
    JSON-decoded."""
    with open(path, "rb") as f:
        out = {}
        for record in _reader(f).iter_metadata():
            values = dict(record.metadata)
            if record.name == "whleaper/recorder":
                values = {k: json.loads(v) for k, v in values.items()}
            out[record.name] = values
        return out


def channel_info(path: str | Path) -> dict[str, dict]:
    """topic → {message_encoding, schema (name or None), metadata} of every channel."""
    with open(path, "rb") as f:
        summary = _reader(f).get_summary()
    if summary is None:
        raise RecordingError(f"{path}: no summary section (the recording was not finished)")
    out = {}
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        out[channel.topic] = {"message_encoding": channel.message_encoding,
                              "schema": schema.name if schema is not None else None,
                              "metadata": dict(channel.metadata)}
    return out


@dataclass
class ChannelSummary:
    """One topic of a recording. ``missing`` (seqs skipped, per sender) is None where the messages
    carry no seq (JSON, schemaless); the rate is over the first to last log time."""

    topic: str
    messages: int
    bytes: int
    duration_s: float
    first_seq: int | None = None
    last_seq: int | None = None
    missing: int | None = None
    repeated: int | None = None
    backwards: int | None = None
    senders: int | None = None

    @property
    def rate_hz(self) -> float:
        return (self.messages - 1) / self.duration_s if self.duration_s > 0 and self.messages > 1 else 0.0


def summarize(path: str | Path) -> dict[str, ChannelSummary]:
    """Per-topic counts, seq range and gaps, duration and rate of the recording at ``path``."""
    counts: dict[str, ChannelCounts] = {}
    for msg in read_messages(path, decode=False):
        c = counts.get(msg.topic)
        if c is None:
            c = counts[msg.topic] = ChannelCounts(seq=SeqTracker() if msg.topic in BINARY_TOPICS else None)
            c.first_ns = msg.log_time_ns
        c.messages += 1
        c.bytes += len(msg.data)
        c.last_ns = msg.log_time_ns
        if c.seq is not None:
            ss = sender_seq(msg.topic, msg.data)
            if ss is not None:
                c.seq.add(*ss)
    out = {}
    for topic, c in sorted(counts.items()):
        s = ChannelSummary(topic, c.messages, c.bytes, (c.last_ns - c.first_ns) * 1e-9)
        if c.seq is not None:
            t = c.seq
            s.first_seq, s.last_seq, s.missing, s.repeated, s.backwards, s.senders = (
                t.first_seq, t.last_seq, t.missing, t.repeated, t.backwards, t.senders)
        out[topic] = s
    return out


def format_summary(summaries: dict[str, ChannelSummary]) -> list[str]:
    """One line per channel, for people."""
    lines = []
    for s in summaries.values():
        seq = (f", seq {s.first_seq}..{s.last_seq}, missing {s.missing}"
               + (f", repeated {s.repeated}" if s.repeated else "") + (f", backwards {s.backwards}" if s.backwards else "")
               if s.missing is not None else "")
        rate = f" ({s.rate_hz:.1f} Hz)" if s.duration_s >= 1.0 else ""
        lines.append(f"{s.topic}: {s.messages} messages over {s.duration_s:.2f} s{rate}{seq}")
    return lines
