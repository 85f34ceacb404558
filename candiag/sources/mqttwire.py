"""MQTT 3.1.1 on the wire, for a passive subscriber: what the tap sends and
what it decodes (standard library only, no I/O).

Sent by the tap: :func:`connect` (clean session, keepalive, client id),
:func:`subscribe` (several topics, one QoS), :data:`PINGREQ_PACKET`,
:data:`DISCONNECT_PACKET`. :func:`publish` is for tests and tools.

Received: :class:`Decoder` turns a byte stream into packets ``(type,
flags, body)``, whatever the reads cut (a packet split across reads, many
packets in one), and skips a PUBLISH over its bound (:data:`OVERSIZED`); :func:`decode_connack`, :func:`decode_suback` and
:func:`decode_publish` read the bodies the tap expects. Anything that breaks
the protocol raises :class:`ProtocolError`; the connection is then unusable
(close it and connect again).

Decoding is cheap: a packet's body and a message's payload are slices of
the bytes read (no per-byte loop but over the 1-4 bytes of a remaining
length), numbers come from indexing bytes.

References are to the OASIS MQTT 3.1.1 standard (section numbers).
"""

from __future__ import annotations

from typing import Iterable, Iterator

# Control packet types (2.2.1).
CONNECT = 1
CONNACK = 2
PUBLISH = 3
PUBACK = 4
PUBREC = 5
PUBREL = 6
PUBCOMP = 7
SUBSCRIBE = 8
SUBACK = 9
UNSUBSCRIBE = 10
UNSUBACK = 11
PINGREQ = 12
PINGRESP = 13
DISCONNECT = 14

PACKET_NAMES = {
    CONNECT: "CONNECT", CONNACK: "CONNACK", PUBLISH: "PUBLISH", PUBACK: "PUBACK",
    PUBREC: "PUBREC", PUBREL: "PUBREL", PUBCOMP: "PUBCOMP", SUBSCRIBE: "SUBSCRIBE",
    SUBACK: "SUBACK", UNSUBSCRIBE: "UNSUBSCRIBE", UNSUBACK: "UNSUBACK", PINGREQ: "PINGREQ",
    PINGRESP: "PINGRESP", DISCONNECT: "DISCONNECT",
}

#: The largest remaining length four bytes encode (2.2.3).
MAX_REMAINING_LENGTH = 268_435_455
#: The decoder's default bound on a whole packet (fixed header included).
DEFAULT_MAX_PACKET = 1 << 20
#: What :meth:`Decoder.feed` yields for a PUBLISH larger than its bound, in
#: place of the packet type (not an MQTT type: those are four bits).
OVERSIZED = 16

#: CONNACK return codes (3.2.2.3); 0 is "connection accepted".
CONNACK_REASONS = {
    0: "connection accepted",
    1: "unacceptable protocol version",
    2: "identifier rejected",
    3: "server unavailable",
    4: "bad user name or password",
    5: "not authorized",
}
#: The SUBACK return code of a refused topic (3.9.3); 0-2 are the QoS granted.
SUBACK_FAILURE = 0x80

PINGREQ_PACKET = b"\xc0\x00"
DISCONNECT_PACKET = b"\xe0\x00"

_PROTOCOL = b"\x00\x04MQTT\x04"  # protocol name and level 4 (3.1.2.1, 3.1.2.2)
_SUBACK_CODES = frozenset((0, 1, 2, SUBACK_FAILURE))


class ProtocolError(ValueError):
    """The peer broke MQTT 3.1.1 (or a bound of ours); the message is the
    reason. The stream cannot be resynchronised: close the connection."""


# -- encoding -----------------------------------------------------------------
def encode_length(length: int) -> bytes:
    """The remaining length ``length`` as 1-4 bytes, 7 bits each, least
    significant first, the top bit set on all but the last (2.2.3)."""
    if not 0 <= length <= MAX_REMAINING_LENGTH:
        raise ValueError(f"remaining length out of range: {length} (0..{MAX_REMAINING_LENGTH})")
    out = bytearray()
    while True:
        byte = length & 0x7F
        length >>= 7
        if not length:
            out.append(byte)
            return bytes(out)
        out.append(byte | 0x80)


def encode_string(text: str) -> bytes:
    """A UTF-8 string with its two-byte length (1.5.3)."""
    data = text.encode("utf-8")
    if len(data) > 0xFFFF:
        raise ValueError(f"string too long: {len(data)} bytes (at most 65535)")
    return len(data).to_bytes(2, "big") + data


def packet(first_byte: int, body: bytes) -> bytes:
    """A packet: the first byte (type << 4 | flags), the remaining length, the body."""
    return bytes((first_byte,)) + encode_length(len(body)) + body


def connect(client_id: str, keepalive_s: int, clean_session: bool = True) -> bytes:
    """CONNECT (3.1) without will, user name or password."""
    if not isinstance(keepalive_s, int) or not 0 <= keepalive_s <= 0xFFFF:
        raise ValueError(f"keepalive out of range: {keepalive_s!r} (an integer 0..65535)")
    flags = 0x02 if clean_session else 0x00
    body = _PROTOCOL + bytes((flags,)) + keepalive_s.to_bytes(2, "big") + encode_string(client_id)
    return packet(CONNECT << 4, body)


def subscribe(packet_id: int, topics: Iterable[str], qos: int = 0) -> bytes:
    """SUBSCRIBE (3.8) of ``topics``, each at ``qos``; the fixed header's
    flags are 0b0010 (3.8.1)."""
    _check_packet_id(packet_id)
    if qos not in (0, 1, 2):
        raise ValueError(f"bad QoS: {qos!r}")
    parts = [packet_id.to_bytes(2, "big")]
    for topic in topics:
        if not topic:
            raise ValueError("empty topic filter")
        parts.append(encode_string(topic) + bytes((qos,)))
    if len(parts) == 1:
        raise ValueError("SUBSCRIBE needs at least one topic")
    return packet(SUBSCRIBE << 4 | 0x02, b"".join(parts))


def publish(topic: str, payload: bytes, qos: int = 0, packet_id: int | None = None,
            retain: bool = False, dup: bool = False) -> bytes:
    """PUBLISH (3.3); a packet identifier with QoS 1 and 2 only."""
    if qos not in (0, 1, 2):
        raise ValueError(f"bad QoS: {qos!r}")
    body = encode_string(topic)
    if qos:
        if packet_id is None:
            raise ValueError("QoS 1 and 2 need a packet identifier")
        _check_packet_id(packet_id)
        body += packet_id.to_bytes(2, "big")
    elif packet_id is not None:
        raise ValueError("QoS 0 has no packet identifier")
    flags = (0x08 if dup else 0) | qos << 1 | (0x01 if retain else 0)
    return packet(PUBLISH << 4 | flags, body + bytes(payload))


def pingreq() -> bytes:
    """PINGREQ (3.12)."""
    return PINGREQ_PACKET


def disconnect() -> bytes:
    """DISCONNECT (3.14)."""
    return DISCONNECT_PACKET


def _check_packet_id(packet_id: int) -> None:
    if not isinstance(packet_id, int) or not 1 <= packet_id <= 0xFFFF:
        raise ValueError(f"bad packet identifier: {packet_id!r} (1..65535)")


# -- decoding -----------------------------------------------------------------
class Decoder:
    """A stream of packets from the bytes read. :meth:`feed` keeps what is
    incomplete for the next call. A PUBLISH larger than ``max_packet`` bytes
    (fixed header included) is skipped, up to MQTT's own limit: it is
    yielded as ``(OVERSIZED, flags, head)``, ``head`` the start of its body
    that came with its header (enough for :func:`oversized_topic`
    normally), :attr:`oversized` its size, and the rest of it is read and
    dropped as it comes, never buffered; the stream goes on after it. Any
    other packet larger than ``max_packet`` is refused as soon as its header
    is read. After a :class:`ProtocolError` the decoder refuses everything:
    make a new one for the next connection.

    :attr:`end` is where in the stream (bytes fed since it was made) the
    packet just yielded ends: a reader that knows by when each byte came
    knows by when each packet had come whole."""

    __slots__ = ("max_packet", "oversized", "end", "_fed", "_buf", "_need", "_skip", "_error")

    def __init__(self, max_packet: int = DEFAULT_MAX_PACKET) -> None:
        if not 2 <= max_packet <= MAX_REMAINING_LENGTH + 5:
            raise ValueError(f"bad max_packet: {max_packet!r}")
        self.max_packet = max_packet
        #: the size (fixed header included) of the last PUBLISH skipped
        self.oversized = 0
        #: the stream offset just after the packet last yielded (of an
        #: oversized one: after the part of it that came)
        self.end = 0
        self._fed = 0  # bytes fed in all
        self._buf = bytearray()  # the start of an incomplete packet
        self._need = 0  # how many bytes (from the packet's start) it needs at least
        self._skip = 0  # bytes of a skipped PUBLISH still to drop
        self._error: str | None = None

    @property
    def pending(self) -> int:
        """Bytes kept for an incomplete packet."""
        return len(self._buf)

    def feed(self, data: bytes) -> Iterator[tuple[int, int, bytes]]:
        """Yield each packet completed by ``data``: ``(type, flags, body)``,
        the type and flags being the first byte's high and low four bits.
        A generator: run it to the end before the next ``feed`` (a packet
        left unread stays buffered). Raises :class:`ProtocolError` where the
        stream breaks, after the good packets before it."""
        if self._error is not None:
            raise ProtocolError(self._error)
        self._fed += len(data)
        if self._skip:  # the rest of a skipped PUBLISH
            drop = min(self._skip, len(data))
            self._skip -= drop
            if self._skip:
                return
            data = data[drop:]
        buf = self._buf
        if buf:
            buf += data
            if len(buf) < self._need:
                return
            data = bytes(buf)
            buf.clear()
        self._need = 0  # (a generator closed early leaves whole packets buffered)
        n = len(data)
        origin = self._fed - n  # where data begins in the stream
        pos = 0
        max_packet = self.max_packet
        try:
            while n - pos >= 2:
                first = data[pos]
                length = data[pos + 1]
                head = 2
                if length & 0x80:
                    length &= 0x7F
                    shift = 7
                    while True:
                        if pos + head >= n:  # the header is not complete yet
                            self._need = n - pos + 1
                            return
                        byte = data[pos + head]
                        head += 1
                        length |= (byte & 0x7F) << shift
                        if not byte & 0x80:
                            break
                        if head == 5:
                            raise ProtocolError(
                                "bad remaining length: a fifth byte (at most four, 2.2.3)")
                        shift += 7
                size = head + length
                end = pos + size
                if size > max_packet:
                    if first >> 4 != PUBLISH:
                        name = PACKET_NAMES.get(first >> 4, f"type {first >> 4}")
                        raise ProtocolError(f"packet too large: {name} of {size} bytes"
                                            f" (at most {max_packet})")
                    start = pos + head
                    pos = min(end, n)
                    self._skip = end - pos
                    self.oversized = size
                    self.end = origin + pos
                    yield OVERSIZED, first & 0x0F, data[start:min(pos, start + 0x10001)]
                    continue
                if end > n:
                    self._need = size
                    return
                body = data[pos + head:end]
                pos = end
                self.end = origin + end
                yield first >> 4, first & 0x0F, body
            self._need = 2
        except ProtocolError as exc:
            self._error = str(exc)
            pos = n
            raise
        finally:
            if pos < n:
                buf += memoryview(data)[pos:]


def oversized_topic(head: bytes) -> str | None:
    """The topic of a skipped PUBLISH from the ``head`` of its body, or
    None when the head does not hold it whole (or it is not UTF-8)."""
    if len(head) < 2:
        return None
    end = 2 + (head[0] << 8 | head[1])
    if len(head) < end:
        return None
    try:
        return head[2:end].decode("utf-8")
    except UnicodeDecodeError:
        return None


def decode_connack(body: bytes) -> tuple[bool, int]:
    """CONNACK (3.2): (session present, return code)."""
    if len(body) != 2:
        raise ProtocolError(f"bad CONNACK: {len(body)} bytes (expected 2)")
    if body[0] & 0xFE:
        raise ProtocolError(f"bad CONNACK: reserved flags set ({body[0]:#04x})")
    return bool(body[0] & 0x01), body[1]


def connack_reason(code: int) -> str:
    """The text of a CONNACK return code (3.2.2.3)."""
    return CONNACK_REASONS.get(code, f"reserved return code {code}")


def decode_suback(body: bytes) -> tuple[int, list[int]]:
    """SUBACK (3.9): (packet identifier, a return code per topic, in the
    SUBSCRIBE's order: the QoS granted, or :data:`SUBACK_FAILURE`)."""
    if len(body) < 3:
        raise ProtocolError(f"bad SUBACK: {len(body)} bytes (at least 3)")
    codes = list(body[2:])
    bad = set(codes) - _SUBACK_CODES
    if bad:
        raise ProtocolError(f"bad SUBACK: return code {min(bad):#04x}")
    return body[0] << 8 | body[1], codes


def decode_publish(flags: int, body: bytes) -> tuple[str, bytes]:
    """PUBLISH (3.3): (topic, payload). With QoS 1 or 2 (the flags) the
    packet identifier after the topic is skipped (never acknowledged here).
    A topic that is not UTF-8, or holds U+0000, is a protocol error."""
    n = len(body)
    if n < 2:
        raise ProtocolError(f"bad PUBLISH: {n} bytes")
    end = 2 + (body[0] << 8 | body[1])
    start = end
    if flags & 0x06:
        if flags & 0x06 == 0x06:
            raise ProtocolError("bad PUBLISH: QoS 3")
        start += 2
    if start > n:
        raise ProtocolError(f"bad PUBLISH: topic and packet identifier need {start} bytes,"
                            f" the packet has {n}")
    try:
        topic = body[2:end].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"bad PUBLISH: topic is not UTF-8 ({exc.reason} at byte"
                            f" {exc.start})") from None
    if "\x00" in topic:
        raise ProtocolError("bad PUBLISH: topic holds U+0000")
    return topic, body[start:]
