"""The tap's MQTT 3.1.1 codec, pure: the bytes it sends, checked against
hand-written packets from the standard, and the stream decoder against
whatever cuts the reads make."""

from __future__ import annotations

import pytest

from candiag.sources import mqttwire as wire
from candiag.sources.mqttwire import Decoder, ProtocolError

# the standard's table 2.4 and the boundaries around it
LENGTHS = [
    (0, b"\x00"), (127, b"\x7f"), (128, b"\x80\x01"), (16383, b"\xff\x7f"),
    (16384, b"\x80\x80\x01"), (2097151, b"\xff\xff\x7f"), (2097152, b"\x80\x80\x80\x01"),
    (268435455, b"\xff\xff\xff\x7f"),
]


def packets(*chunks: bytes, decoder: Decoder | None = None) -> list[tuple[int, int, bytes]]:
    decoder = decoder or Decoder()
    return [p for chunk in chunks for p in decoder.feed(chunk)]


# -- encoding -----------------------------------------------------------------
@pytest.mark.parametrize("length, encoded", LENGTHS)
def test_remaining_length_encodes_as_the_standard_says(length: int, encoded: bytes) -> None:
    assert wire.encode_length(length) == encoded


@pytest.mark.parametrize("length", [-1, 268435456])
def test_remaining_length_out_of_range_is_refused(length: int) -> None:
    with pytest.raises(ValueError, match="remaining length out of range"):
        wire.encode_length(length)


def test_connect_is_the_standards_packet() -> None:
    # 3.1: fixed header, protocol name "MQTT", level 4, flags clean session,
    # keepalive 10, the client id as a UTF-8 string
    assert wire.connect("candiag", 10) == (
        b"\x10\x13" b"\x00\x04MQTT" b"\x04" b"\x02" b"\x00\x0a" b"\x00\x07candiag")
    assert wire.connect("id-1", 300, clean_session=False) == (
        b"\x10\x10\x00\x04MQTT\x04\x00\x01\x2c\x00\x04id-1")


@pytest.mark.parametrize("keepalive", [-1, 65536, 1.5])
def test_connect_refuses_a_keepalive_out_of_range(keepalive: object) -> None:
    with pytest.raises(ValueError, match="keepalive out of range"):
        wire.connect("x", keepalive)  # type: ignore[arg-type]


def test_subscribe_carries_every_topic_with_its_qos() -> None:
    # 3.8: flags 0b0010, packet id, then (string, QoS) per topic
    assert wire.subscribe(1, ["a/b", "c", "ü"]) == (
        b"\x82\x11" b"\x00\x01" b"\x00\x03a/b\x00" b"\x00\x01c\x00" b"\x00\x02\xc3\xbc\x00")
    assert wire.subscribe(0xFFFF, ["t"], qos=1) == b"\x82\x06\xff\xff\x00\x01t\x01"


@pytest.mark.parametrize("packet_id, topics, message", [
    (0, ["t"], "bad packet identifier"), (65536, ["t"], "bad packet identifier"),
    (1, [], "at least one topic"), (1, [""], "empty topic filter"),
])
def test_subscribe_refuses_what_the_standard_forbids(packet_id: int, topics: list[str],
                                                     message: str) -> None:
    with pytest.raises(ValueError, match=message):
        wire.subscribe(packet_id, topics)


def test_a_subscribe_of_many_topics_takes_a_longer_remaining_length() -> None:
    topics = [f"robot/event/topic-{n:03d}" for n in range(20)]
    data = wire.subscribe(7, topics)
    body_len = 2 + sum(2 + len(t) + 1 for t in topics)
    assert body_len > 127 and data[1:3] == wire.encode_length(body_len)
    [(kind, flags, body)] = packets(data)
    assert (kind, flags, len(body)) == (wire.SUBSCRIBE, 2, body_len)


def test_ping_and_disconnect_are_two_bytes() -> None:
    assert wire.pingreq() == wire.PINGREQ_PACKET == b"\xc0\x00"
    assert wire.disconnect() == wire.DISCONNECT_PACKET == b"\xe0\x00"


def test_publish_encodes_flags_and_packet_id() -> None:
    assert wire.publish("a/b", b"hi") == b"\x30\x07\x00\x03a/bhi"
    assert wire.publish("a", b"", qos=1, packet_id=258, retain=True, dup=True) == \
        b"\x3b\x05\x00\x01a\x01\x02"
    with pytest.raises(ValueError):
        wire.publish("a", b"", qos=1)
    with pytest.raises(ValueError):
        wire.publish("a", b"", packet_id=1)


# -- the stream decoder -------------------------------------------------------
@pytest.mark.parametrize("length, encoded", [le for le in LENGTHS if le[0] <= 2097152])
def test_remaining_length_decodes_at_the_boundaries(length: int, encoded: bytes) -> None:
    body = bytes(range(256)) * (length // 256) + bytes(length % 256)
    data = b"\x30" + encoded + body
    decoder = Decoder(max_packet=wire.MAX_REMAINING_LENGTH + 5)
    [(kind, flags, got)] = packets(data, decoder=decoder)
    assert (kind, flags, len(got)) == (wire.PUBLISH, 0, length) and got == body
    assert decoder.pending == 0


def test_the_largest_remaining_length_decodes_before_its_body() -> None:
    decoder = Decoder(max_packet=wire.MAX_REMAINING_LENGTH + 5)
    assert packets(b"\x30\xff\xff\xff\x7f", decoder=decoder) == []
    assert decoder.pending == 5  # waiting for 268435455 bytes, none buffered yet
    # over the default bound (1 MiB) a PUBLISH is skipped, however large MQTT lets it be
    skipping = Decoder()
    assert packets(b"\x30\xff\xff\xff\x7f", decoder=skipping) == [(wire.OVERSIZED, 0, b"")]
    assert skipping.oversized == 268435460 and skipping.pending == 0
    with pytest.raises(ProtocolError, match="packet too large: SUBACK of 268435460 bytes"):
        packets(b"\x90\xff\xff\xff\x7f")  # any other packet is refused


def test_a_fifth_remaining_length_byte_is_refused() -> None:
    decoder = Decoder()
    with pytest.raises(ProtocolError, match="bad remaining length: a fifth byte"):
        packets(b"\x30\xff\xff\xff\xff\x01", decoder=decoder)
    with pytest.raises(ProtocolError, match="a fifth byte"):  # and it stays refused
        packets(b"\xd0\x00", decoder=decoder)
    # refused as soon as the fourth byte says more follows, split or not
    with pytest.raises(ProtocolError, match="a fifth byte"):
        packets(b"\x30\x80", b"\x80", b"\x80\x80")


def test_an_oversized_packet_is_refused_from_its_header() -> None:
    decoder = Decoder(max_packet=100)
    assert packets(b"\x90\x62" + bytes(98), decoder=decoder)[0][2] == bytes(98)  # 100: fine
    with pytest.raises(ProtocolError, match=r"packet too large: SUBACK of 101 bytes \(at most 100\)"):
        packets(b"\x90\x63", decoder=decoder)  # the header alone says it


@pytest.mark.parametrize("cut", [1, 2, 3, 7, 64, 1000, 5000])
def test_an_oversized_publish_is_skipped_and_the_stream_goes_on(cut: int) -> None:
    """Whatever the reads cut: the packets around it come out whole, the
    skipped one as (OVERSIZED, flags, head) with its topic readable, and
    nothing of it is buffered."""
    big = wire.publish("robot/event/map", bytes(range(256)) * 20, retain=True)  # 5,137 bytes
    before, after = wire.publish("a", b"1"), wire.publish("b", b"2")
    stream = before + big + after + big + b"\xd0\x00"
    decoder = Decoder(max_packet=1000)
    got, most_pending = [], 0
    for i in range(0, len(stream), cut):
        got += decoder.feed(stream[i:i + cut])
        most_pending = max(most_pending, decoder.pending)
    assert [(k, f) for k, f, _ in got] == [(wire.PUBLISH, 0), (wire.OVERSIZED, 1),
                                           (wire.PUBLISH, 0), (wire.OVERSIZED, 1),
                                           (wire.PINGRESP, 0)]
    assert [wire.decode_publish(0, b) for k, _, b in got if k == wire.PUBLISH] == \
        [("a", b"1"), ("b", b"2")]
    heads = [b for k, _, b in got if k == wire.OVERSIZED]
    if cut >= 64:  # the head came with the header
        assert [wire.oversized_topic(h) for h in heads] == ["robot/event/map"] * 2
    assert all(big[3:3 + len(h)] == h for h in heads)  # the start of its body (header: 3 bytes)
    assert decoder.oversized == len(big) and decoder.pending == 0
    assert most_pending < 1000  # never buffered


def test_the_topic_of_an_oversized_publish_needs_its_whole_head() -> None:
    assert wire.oversized_topic(b"\x00\x03abcdef") == "abc"
    assert wire.oversized_topic(b"\x00\x03ab") is None
    assert wire.oversized_topic(b"\x00") is None
    assert wire.oversized_topic(b"\x00\x01\xff") is None


STREAM_PARTS = [
    b"\x20\x02\x00\x00",                                    # CONNACK
    b"\x90\x04\x00\x01\x00\x80",                             # SUBACK
    wire.publish("robot/event/a", b'{"n": 1}'),              # PUBLISH QoS 0
    wire.publish("robot/call/x/request", b'{"id": 7}', qos=1, packet_id=9),
    b"\xd0\x00",                                             # PINGRESP
    wire.publish("t", bytes(range(200))),                    # a two-byte remaining length
    wire.publish("e", b""),                                  # empty payload
]
STREAM = b"".join(STREAM_PARTS)


def test_several_packets_in_one_read() -> None:
    got = packets(STREAM)
    assert [(k, f) for k, f, _ in got] == [(2, 0), (9, 0), (3, 0), (3, 2), (13, 0), (3, 0), (3, 0)]
    assert got[0][2] == b"\x00\x00" and got[4][2] == b""
    assert wire.decode_publish(got[3][1], got[3][2]) == ("robot/call/x/request", b'{"id": 7}')


@pytest.mark.parametrize("cut", range(1, len(STREAM)))
def test_a_stream_split_anywhere_gives_the_same_packets(cut: int) -> None:
    decoder = Decoder()
    assert packets(STREAM[:cut], STREAM[cut:], decoder=decoder) == packets(STREAM)
    assert decoder.pending == 0


def test_a_stream_fed_byte_by_byte_gives_the_same_packets() -> None:
    decoder = Decoder()
    assert packets(*(STREAM[i:i + 1] for i in range(len(STREAM))), decoder=decoder) == \
        packets(STREAM)
    assert decoder.pending == 0


def test_a_stream_split_twice_anywhere_gives_the_same_packets() -> None:
    expected = packets(STREAM)
    for a in range(0, len(STREAM), 7):
        for b in range(a, len(STREAM), 11):
            assert packets(STREAM[:a], STREAM[a:b], STREAM[b:]) == expected, (a, b)


def test_packets_before_a_bad_one_are_yielded_first() -> None:
    decoder = Decoder()
    got = []
    with pytest.raises(ProtocolError):
        for packet in decoder.feed(STREAM_PARTS[0] + b"\x30\xff\xff\xff\xff"):
            got.append(packet)
    assert got == [(2, 0, b"\x00\x00")]


def test_a_partly_read_feed_keeps_the_rest() -> None:
    decoder = Decoder()
    first = next(iter(decoder.feed(STREAM)))  # the generator is dropped after one packet
    assert first == (2, 0, b"\x00\x00")
    assert packets(b"", decoder=decoder) == packets(STREAM)[1:]


# -- bodies -------------------------------------------------------------------
@pytest.mark.parametrize("code, reason", [
    (0, "connection accepted"), (1, "unacceptable protocol version"), (2, "identifier rejected"),
    (3, "server unavailable"), (4, "bad user name or password"), (5, "not authorized"),
    (6, "reserved return code 6"),
])
def test_connack_codes_read_as_the_standard_says(code: int, reason: str) -> None:
    assert wire.decode_connack(bytes((0, code))) == (False, code)
    assert wire.connack_reason(code) == reason


def test_connack_session_present_and_bad_ones() -> None:
    assert wire.decode_connack(b"\x01\x00") == (True, 0)
    with pytest.raises(ProtocolError, match="bad CONNACK: 3 bytes"):
        wire.decode_connack(b"\x00\x00\x00")
    with pytest.raises(ProtocolError, match="reserved flags"):
        wire.decode_connack(b"\x02\x00")


def test_suback_gives_the_code_of_each_topic() -> None:
    assert wire.decode_suback(b"\x01\x02\x00\x80\x01\x02\x80") == (258, [0, 128, 1, 2, 128])
    assert wire.decode_suback(b"\x00\x05\x80") == (5, [wire.SUBACK_FAILURE])
    with pytest.raises(ProtocolError, match="bad SUBACK: return code 0x03"):
        wire.decode_suback(b"\x00\x01\x00\x03")
    with pytest.raises(ProtocolError, match="bad SUBACK: 2 bytes"):
        wire.decode_suback(b"\x00\x01")


def test_publish_qos0_is_topic_then_payload() -> None:
    assert wire.decode_publish(0, b"\x00\x03a/b{\"x\": 1}") == ("a/b", b'{"x": 1}')
    assert wire.decode_publish(0x01, b"\x00\x01t") == ("t", b"")  # retain: same layout
    assert wire.decode_publish(0, b"\x00\x02" + "ü".encode() + b"\xff") == ("ü", b"\xff")


@pytest.mark.parametrize("flags", [0x02, 0x04, 0x0a])
def test_publish_qos1_and_qos2_skip_the_packet_identifier(flags: int) -> None:
    assert wire.decode_publish(flags, b"\x00\x03a/b\x12\x34payload") == ("a/b", b"payload")
    assert wire.decode_publish(flags, b"\x00\x01t\x00\x01") == ("t", b"")


@pytest.mark.parametrize("flags, body, message", [
    (0, b"\x00", "bad PUBLISH: 1 bytes"),
    (0, b"\x00\x05abc", "topic and packet identifier need 7 bytes, the packet has 5"),
    (0x02, b"\x00\x01t\x00", "need 5 bytes, the packet has 4"),
    (0x06, b"\x00\x01t\x00\x01", "QoS 3"),
    (0, b"\x00\x02\xff\xfe", "topic is not UTF-8"),
    (0, b"\x00\x03\xed\xa0\x80", "topic is not UTF-8"),  # a surrogate (1.5.3)
    (0, b"\x00\x03a\x00b", "topic holds U\\+0000"),
])
def test_a_bad_publish_is_a_protocol_error(flags: int, body: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        wire.decode_publish(flags, body)


def test_publish_round_trips_through_the_decoder() -> None:
    data = wire.publish("robot/event/ü", b"\x00\xff" * 100, qos=2, packet_id=65535)
    [(kind, flags, body)] = packets(data)
    assert (kind, flags) == (wire.PUBLISH, 4)
    assert wire.decode_publish(flags, body) == ("robot/event/ü", b"\x00\xff" * 100)


def test_a_feed_dropped_after_completing_a_large_packet_keeps_the_small_ones_after_it() -> None:
    big = wire.publish("t", bytes(300))
    decoder = Decoder()
    assert packets(big[:10], decoder=decoder) == []  # waiting for 300-odd bytes
    first = next(iter(decoder.feed(big[10:] + b"\x20\x02\x00\x00\xd0\x00")))
    assert first[0] == wire.PUBLISH and len(first[2]) == 303
    assert packets(b"", decoder=decoder) == [(2, 0, b"\x00\x00"), (13, 0, b"")]


def test_the_decoder_tells_where_in_the_stream_each_packet_ends() -> None:
    """Decoder.end: the stream offset after each packet yielded, whatever
    the cuts of the reads (a packet split, several in one read, a header
    split in its length) and after a skipped oversized PUBLISH: the tap
    stamps a message by when its last byte came."""
    a = wire.publish("t", b"x" * 5)
    big = wire.publish("t", b"y" * 300)  # over max_packet: skipped
    b = wire.publish("t", b"z" * 200)  # a two-byte remaining length
    stream = a + big + b + a
    ends = [len(a), len(a) + len(big), len(a + big + b), len(stream)]
    for cuts in ([], [3], [len(a) + 1], [len(a + big) + 2], list(range(1, len(stream)))):
        decoder = Decoder(max_packet=256)
        seen = []
        start = 0
        for cut in [*cuts, len(stream)]:
            for kind, _flags, _body in decoder.feed(stream[start:cut]):
                seen.append((kind, decoder.end))
            start = cut
        # the oversized one is told when its header came, ended where that read did
        assert [k for k, _ in seen] == [wire.PUBLISH, wire.OVERSIZED, wire.PUBLISH, wire.PUBLISH]
        assert [e for k, e in seen if k == wire.PUBLISH] == [ends[0], ends[2], ends[3]], cuts
        assert len(a) < seen[1][1] <= ends[1]
