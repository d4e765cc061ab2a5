"""BIS Vista codec, stream decoder, driver and emulator (real ptys, real pyserial)."""

from __future__ import annotations

import asyncio
import logging
import math
import os
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adapters import bisvista as bv
from claddaemon.devices import DeviceDisconnected, DeviceTimeout
from sim_devices.bisvista_emulator import BISVistaEmulator

# ---------------------------------------------------------------------------- codec: vectors


def test_ack_golden_bytes():
    assert bv.encode_ack(5) == bytes.fromhex("baab 0500 0000 0200 0000")
    assert bv.encode_nak(0x1234) == bytes.fromhex("baab 3412 0000 0300 0000")


def test_checksum_is_byte_sum_mod_65536():
    assert bv.checksum(b"\x01\x02\xff") == 0x102
    assert bv.checksum(b"\xff" * 300) == (255 * 300) & 0xFFFF


def test_processed_packet_layout_offsets():
    pv = bv.ProcessedVariables(bsr=123, sef95=1450, bis=456, total_power=6543, emg=2789,
                               sqi=876, artifacts=0x11, t_ms=90_000)
    pkt = bv.build_data_packet(7, 9, pv)
    assert len(pkt) == 50
    assert pkt[:2] == b"\xba\xab"
    assert struct.unpack_from("<HHH", pkt, 2) == (7, 40, bv.TYPE_DATA)
    assert struct.unpack_from("<IIHH", pkt, 8) == (4, 0x34, 9, 28)
    assert struct.unpack_from("<Ii", pkt, 20) == (1, 90_000)  # our extension: flags, t_ms
    assert struct.unpack_from("<hhhhhHii", pkt, 28) == (123, 1450, 456, 6543, 2789, 0, 876, 0x11)
    assert struct.unpack_from("<H", pkt, 48)[0] == sum(pkt[8:48]) & 0xFFFF


def test_request_and_stop_layout():
    pkt = bv.build_data_packet(1, 2, bv.RequestProcessed(0, 5))
    assert struct.unpack_from("<IIHH", pkt, 8) == (4, 0x73, 2, 3)
    assert pkt[20:23] == bytes([0]) + struct.pack("<H", 5)
    assert bv.decode_request(bytes([1])) == bv.RequestProcessed(1, None)  # short form
    stop = bv.build_data_packet(3, 4, bv.StopProcessed())
    assert struct.unpack_from("<IIHH", stop, 8) == (4, 0x74, 4, 0)


@pytest.mark.parametrize("body", [bytes([0]) + struct.pack("<H", 2), bytes([2, 1, 0]), b"", b"\0\0"])
def test_request_rejects_bad_body(body):
    with pytest.raises(bv.MessageError):
        bv.decode_request(body)


def test_encoders_reject_out_of_range():
    with pytest.raises(ValueError):
        bv.encode_request(bv.RequestProcessed(0, 2))
    with pytest.raises(ValueError):
        bv.encode_processed_vars(bv.ProcessedVariables(bsr=40000))
    with pytest.raises(ValueError):
        bv.encode_packet(70000, 1)
    with pytest.raises(ValueError):
        bv.encode_packet(0, 4)


def test_decode_packet_errors():
    good = bv.encode_ack(1)
    with pytest.raises(bv.ChecksumError):
        bv.decode_packet(bv.encode_packet(1, 1, b"x" * 12)[:-1] + b"\0")
    with pytest.raises(bv.CodecError):
        bv.decode_packet(good[:-1])
    with pytest.raises(bv.CodecError):
        bv.decode_packet(b"\xab\xba" + good[2:])
    with pytest.raises(bv.MessageError):
        bv.decode_data(struct.pack("<IIHH", 4, 0x34, 0, 5) + b"abc")
    with pytest.raises(bv.MessageError):
        bv.decode_processed_vars(b"\0" * 27)


def test_processed_body_with_more_channel_sets_uses_first():
    body = bv.encode_processed_vars(bv.ProcessedVariables(bsr=10, bis=500, sqi=900))
    more = body + bv.PV_BLOCK.pack(999, 0, 1, 0, 0, 0, 0, 0)
    assert bv.decode_processed_vars(more) == bv.decode_processed_vars(body)


# ---------------------------------------------------------------------------- marker mapping


def test_marker_mapping_bsr_and_bis():
    pv = bv.ProcessedVariables(bsr=957, bis=400, sqi=875)
    assert bv.marker_from_vars(pv, "bsr") == (pytest.approx(0.957), "ok")  # 95.7 % -> 0.957
    assert bv.marker_from_vars(pv, "bis") == (pytest.approx(0.6), "ok")  # BIS 40 -> 0.6
    assert bv.quality_from_vars(pv) == pytest.approx(87.5)
    assert pv.bsr_pct == pytest.approx(95.7) and pv.bis_index == pytest.approx(40.0)


@pytest.mark.parametrize("raw,status", [(-3277, "invalid"), (-32768, "invalid"),
                                        (-3276, "out_of_range"), (1001, "out_of_range")])
def test_marker_invalid_and_out_of_range(raw, status):
    for marker in bv.MARKERS:
        value, got = bv.marker_from_vars(bv.ProcessedVariables(bsr=raw, bis=raw), marker)
        assert math.isnan(value) and got == status


def test_invalid_sqi_gives_zero_quality():
    assert bv.quality_from_vars(bv.ProcessedVariables(sqi=-32768)) == 0.0
    assert math.isnan(bv.ProcessedVariables(sqi=-32768).sqi_pct)


@settings(deadline=None)
@given(y=st.floats(0, 1), q=st.floats(0, 100), marker=st.sampled_from(bv.MARKERS))
def test_marker_inverse_roundtrip(y, q, marker):
    pv = bv.vars_from_marker(y, q, marker)
    value, status = bv.marker_from_vars(pv, marker)
    assert status == "ok" and abs(value - y) <= 0.0005 + 1e-12
    assert abs(bv.quality_from_vars(pv) - q) <= 0.05 + 1e-9


def test_marker_inverse_nan_is_sentinel():
    for marker in bv.MARKERS:
        assert bv.marker_from_vars(bv.vars_from_marker(math.nan, 50, marker), marker)[1] == "invalid"


def test_seq_unwrapper():
    u = bv.SeqUnwrapper()
    assert [u(x) for x in (65534, 65535, 0, 1)] == [65534, 65535, 65536, 65537]
    assert u(1) is None and u(0) is None  # duplicate, late
    assert u(5) == 65541  # gap (dropped samples)
    assert u(30000) == 65541 + 30000 - 5  # long forward jump
    assert u(100) == 65541 + 30000 - 5 + 1 and u.restarts == 1  # big step back: restart
    assert u(101) == 65541 + 30000 - 5 + 2


# ---------------------------------------------------------------------------- stream decoder


def _pv_packet(link_seq, msg_seq=0, **kw):
    return bv.build_data_packet(link_seq, msg_seq, bv.ProcessedVariables(**kw))


def test_stream_byte_by_byte():
    data = _pv_packet(1) + bv.encode_ack(2) + _pv_packet(3)
    dec = bv.StreamDecoder()
    events = [e for b in data for e in dec.feed(bytes([b]))] + dec.flush()
    assert [(e.seq, e.ptype) for e in events] == [(1, 1), (2, 2), (3, 1)]
    assert all(isinstance(e, bv.Packet) for e in events)


def test_sync_inside_payload_does_not_break_the_next_frame():
    # artifacts 0xABBA -> "BA AB" in the payload; t_ms plants a second one
    p1 = _pv_packet(1, artifacts=0x0000ABBA, t_ms=0x0001ABBA)
    assert p1[2:].count(bv.SYNC) >= 2
    p2 = _pv_packet(2)
    events = bv.decode_stream(p1 + p2)
    assert [e.seq for e in events] == [1, 2] and all(isinstance(e, bv.Packet) for e in events)


def test_false_header_in_garbage_resyncs_to_next_packet():
    real = _pv_packet(9, bsr=500)
    fake = struct.pack("<2sHHH", bv.SYNC, 77, 40, 1) + struct.pack("<IIHH", 4, 0x34, 0, 28)
    events = bv.decode_stream(b"junk" + fake + real)
    packets = bv.iter_packets(events)
    assert [p.seq for p in packets] == [9]
    assert any(isinstance(e, bv.Truncated) for e in events)
    assert sum(e.size for e in events) == len(b"junk" + fake + real)


def test_truncated_then_valid():
    a, b = _pv_packet(1), _pv_packet(2)
    events = bv.decode_stream(a[:30] + b)
    assert [p.seq for p in bv.iter_packets(events)] == [2]
    assert isinstance(events[0], bv.Truncated) and events[0].size == 30


def test_bad_checksum_then_valid():
    a = bytearray(_pv_packet(1))
    a[-1] ^= 0x40
    events = bv.decode_stream(bytes(a) + _pv_packet(2))
    assert isinstance(events[0], bv.BadChecksum) and events[0].seq == 1 and events[0].size == 50
    assert [p.seq for p in bv.iter_packets(events)] == [2]


def test_impossible_header_is_garbage():
    events = bv.decode_stream(bv.SYNC + b"\0\0\xff\xff\x01\x00" + bv.encode_ack(4))
    assert isinstance(events[0], bv.Garbage)
    assert [p.seq for p in bv.iter_packets(events)] == [4]


def test_abandon_gives_up_a_stalled_candidate():
    dec = bv.StreamDecoder()
    # a plausible header claiming a long payload, then a real packet: nothing completes yet
    head = struct.pack("<2sHHH", bv.SYNC, 1, 1000, 1) + struct.pack("<IIHH", 4, 0x34, 0, 988)
    assert dec.feed(head + _pv_packet(5)) == [] and dec.pending
    events = dec.abandon()
    assert isinstance(events[0], bv.Truncated)
    assert [p.seq for p in bv.iter_packets(events)] == [5]
    assert dec.pending == 0


# ---------------------------------------------------------------------------- properties

u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-32768, 32767)
i32 = st.integers(-(2**31), 2**31 - 1)
pv_st = st.builds(bv.ProcessedVariables, bsr=i16, sef95=i16, bis=i16, total_power=i16, emg=i16,
                  sqi=i32, artifacts=i32, t_ms=st.none() | i32)
req_st = st.builds(bv.RequestProcessed, arg=st.sampled_from((0, 1)),
                   period_s=st.none() | st.sampled_from(bv.PERIODS_S))
msg_st = st.one_of(pv_st, req_st, st.just(bv.StopProcessed()),
                   st.builds(bv.UnknownMessage, message_id=st.integers(0, 2**32 - 1).filter(
                       lambda m: m not in (0x34, 0x73, 0x74)), body=st.binary(max_size=64)))
packet_st = st.one_of(
    st.builds(lambda s, m, r, msg: bv.build_data_packet(s, m, msg, r), u16, u16,
              st.integers(0, 2**32 - 1), msg_st),
    st.builds(bv.encode_ack, u16), st.builds(bv.encode_nak, u16))


@settings(deadline=None)
@given(seq=u16, ptype=st.sampled_from(bv.PACKET_TYPES), payload=st.binary(max_size=300))
def test_roundtrip_packet(seq, ptype, payload):
    assert bv.decode_packet(bv.encode_packet(seq, ptype, payload)) == bv.Packet(seq, ptype, payload)


@settings(deadline=None)
@given(r=st.integers(0, 2**32 - 1), m=st.integers(0, 2**32 - 1), s=u16, body=st.binary(max_size=200))
def test_roundtrip_data(r, m, s, body):
    msg = bv.DataMessage(r, m, s, body)
    assert bv.decode_data(bv.encode_data(msg)) == msg


@settings(deadline=None)
@given(pv=pv_st)
def test_roundtrip_processed_vars(pv):
    assert bv.decode_processed_vars(bv.encode_processed_vars(pv)) == pv


@settings(deadline=None)
@given(req=req_st)
def test_roundtrip_request(req):
    assert bv.decode_request(bv.encode_request(req)) == req


@settings(deadline=None)
@given(link=u16, mseq=u16, msg=msg_st)
def test_roundtrip_full_message(link, mseq, msg):
    pkt = bv.decode_packet(bv.build_data_packet(link, mseq, msg))
    data, got = bv.parse_data_packet(pkt)
    assert (pkt.seq, data.seq, data.routing_id, got) == (link, mseq, 4, msg)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=600) | st.lists(st.sampled_from(
    [b"\xba", b"\xab", b"\xba\xab", b"\0", b"\x01\0", b"\x0c\0", b"(\0", b"\xff"]), max_size=200).map(b"".join),
    cuts=st.lists(st.integers(0, 600), max_size=8))
def test_any_bytes_yield_only_events_and_every_byte_is_accounted(data, cuts):
    dec = bv.StreamDecoder()
    events = []
    last = 0
    for c in sorted(cuts) + [len(data)]:
        c = min(c, len(data))
        events += dec.feed(data[last:c])
        last = max(last, c)
    events += dec.flush()
    assert all(isinstance(e, (bv.Packet, bv.StreamError)) for e in events)
    assert sum(e.size for e in events) == len(data)
    assert dec.pending == 0


@settings(max_examples=200, deadline=None)
@given(frames=st.lists(packet_st, max_size=6), cuts=st.lists(st.integers(0, 400), max_size=10))
def test_valid_frames_decode_identically_under_any_chunking(frames, cuts):
    data = b"".join(frames)
    whole = bv.decode_stream(data)
    assert bv.iter_packets(whole) == [bv.decode_packet(f) for f in frames]
    assert len(whole) == len(frames)
    dec = bv.StreamDecoder()
    chunked, last = [], 0
    for c in sorted(cuts) + [len(data)]:
        chunked += dec.feed(data[last:max(last, min(c, len(data)))])
        last = max(last, min(c, len(data)))
    assert bv.iter_packets(chunked + dec.flush()) == bv.iter_packets(whole)


@settings(max_examples=300, deadline=None)
@given(garbage=st.binary(max_size=200) | st.lists(st.sampled_from(
    [b"\xba\xab", b"\xba", b"\x01\0", b"\x02\0", b"\0\0", b"(\0", b"\x1c\0", b"\x04\0\0\0", b"4\0\0\0"]),
    max_size=60).map(b"".join), frame=packet_st, after=st.lists(packet_st, max_size=2))
def test_valid_frame_after_garbage_is_recovered(garbage, frame, after):
    events = bv.decode_stream(garbage + frame + b"".join(after))
    want = bv.decode_packet(frame)
    start = len(garbage)
    recovered = [p for p in bv.iter_packets(events) if p.offset == start]
    if recovered:
        assert recovered == [want]
        tail = [p for p in bv.iter_packets(events) if p.offset >= start + len(frame)]
        assert tail == [bv.decode_packet(f) for f in after]
    else:
        # the only excuse: a checksum-valid candidate that starts in the garbage and overlaps it
        assert any(p.offset < start < p.offset + p.size for p in bv.iter_packets(events))


# ---------------------------------------------------------------------------- driver <-> emulator


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20))


@pytest.fixture
def emu():
    e = BISVistaEmulator(marker="bsr")
    e.start()
    yield e
    e.stop()


def monitor(port, **kw):
    kw.setdefault("reconnect_min_s", 0.05)
    kw.setdefault("reconnect_max_s", 0.2)
    kw.setdefault("open_timeout_s", 1.0)
    return bv.BISVistaMonitor(port, **kw)


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_open_sends_periodic_request_and_receives_samples(emu):
    async def main():
        clock = Clock()
        got = []
        mon = monitor(emu.port, period_s=5, now_min=clock, on_sample=got.append)
        await mon.open()
        assert emu.wait_streaming(1.0) and emu.period_s == 5 and emu.request_arg == 0
        assert mon.stats["acks_rx"] == 1 and mon.latest() is None
        for k in range(5):
            clock.t = k * 5 / 60
            s = emu.publish(0.4 + 0.1 * k, 90.0, t_min=clock.t)
            assert await mon.wait_seq(s, 1.0)
        assert [x.seq for x in got] == [0, 1, 2, 3, 4]
        assert [x.value for x in got] == pytest.approx([0.4, 0.5, 0.6, 0.7, 0.8])
        assert all(x.valid and x.quality == 90.0 for x in got)
        assert [x.t for x in got] == pytest.approx([k * 5 / 60 for k in range(5)])
        assert emu.wait_stat("acks_rx", 5)  # the host ACKs every sample
        await mon.close()
        assert emu.wait_streaming(1.0, value=False)  # close sends stop
        await mon.close()
    run(main())


@pytest.mark.parametrize("marker", ["bsr", "bis"])
def test_marker_mapping_end_to_end(marker):
    with BISVistaEmulator(marker=marker) as e:
        async def main():
            mon = monitor(e.port, marker=marker)
            await mon.open()
            e.wait_streaming(1.0)
            s = e.publish(0.837, 77.7)
            assert await mon.wait_seq(s, 1.0)
            smp, pv = mon.latest(), mon.latest_vars()
            assert smp.value == pytest.approx(0.837) and smp.quality == pytest.approx(77.7)
            if marker == "bsr":
                assert pv.bsr == 837 and pv.bsr_pct == pytest.approx(83.7)
            else:
                assert pv.bis == 163 and pv.bis_index == pytest.approx(16.3)
            await mon.close()
        run(main())


def test_device_time_extension_and_clock(emu):
    async def main():
        mon = monitor(emu.port, use_device_time=True, now_min=lambda: 999.0)
        await mon.open()
        emu.wait_streaming(1.0)
        assert await mon.wait_seq(emu.publish(0.5, 100, t_min=12.5), 1.0)
        assert mon.latest().t == pytest.approx(12.5)
        assert await mon.wait_seq(emu.publish(0.5, 100), 1.0)  # no timestamp: falls back
        assert mon.latest().t == 999.0
        await mon.close()
    run(main())


def test_invalid_sentinel_low_sqi_and_frozen(emu):
    async def main():
        got = []
        mon = monitor(emu.port, min_quality_pct=40.0, on_sample=got.append)
        await mon.open()
        emu.wait_streaming(1.0)
        emu.inject("invalid")
        emu.publish(0.5, 90)
        s = emu.publish(0.6, 90)
        assert await mon.wait_seq(s, 1.0)
        assert math.isnan(got[0].value) and got[0].status == "invalid" and not got[0].valid
        assert got[1].valid and got[1].value == pytest.approx(0.6)
        emu.set_low_sqi(12.3)
        assert await mon.wait_seq(emu.publish(0.7, 95), 1.0)
        assert got[-1].quality == pytest.approx(12.3) and got[-1].status == "low_quality"
        assert got[-1].value == pytest.approx(0.7)
        emu.set_low_sqi(None)
        emu.set_frozen(True)
        for y in (0.1, 0.2):
            s = emu.publish(y, 50)
        assert await mon.wait_seq(s, 1.0)
        assert [x.value for x in got[-2:]] == pytest.approx([0.7, 0.7])  # frozen at last sent
        assert got[-1].seq == got[-2].seq + 1
        await mon.close()
    run(main())


@pytest.mark.parametrize("fault,first_delivered", [
    ("bad_checksum", False), ("bit_error", False), ("truncate", False), ("dropout", False),
    ("garbage", True), ("false_header", True), ("false_split", True)])
def test_protocol_fault_is_skipped_and_next_packet_accepted(emu, fault, first_delivered):
    async def main():
        got = []
        mon = monitor(emu.port, on_sample=got.append)
        await mon.open()
        emu.wait_streaming(1.0)
        assert await mon.wait_seq(emu.publish(0.1, 100), 1.0)
        emu.inject(fault)
        s1 = emu.publish(0.2, 100)
        s2 = emu.publish(0.3, 100)
        s3 = emu.publish(0.4, 100)
        assert await mon.wait_seq(s3, 2.0)
        seqs = [x.seq for x in got]
        assert (s1 in seqs) == first_delivered
        assert seqs[-2:] == [s2, s3] and seqs == sorted(seqs)
        assert [x.value for x in got if x.seq in (s2, s3)] == pytest.approx([0.3, 0.4])
        if fault in ("bad_checksum", "bit_error"):
            assert mon.stats["bad_checksum"] + mon.stats["truncated"] == 1
            assert mon.stats["naks_tx"] == mon.stats["bad_checksum"]
        if fault == "false_split":
            assert mon.stats["garbage_bytes"] == 0 and mon.stats["truncated"] == 0
        await mon.close()
    run(main())


def test_nak_triggers_retransmission():
    with BISVistaEmulator(retransmit_on_nak=True) as e:
        async def main():
            got = []
            mon = monitor(e.port, on_sample=got.append)
            await mon.open()
            e.wait_streaming(1.0)
            e.inject("bad_checksum")
            s1 = e.publish(0.25, 100)
            assert await mon.wait_seq(s1, 1.0)
            assert [x.seq for x in got] == [s1] and e.stats["retransmits"] == 1
            await mon.close()
        run(main())


def test_slow_replies_still_arrive(emu):
    async def main():
        emu.set_delay(0.3)
        mon = monitor(emu.port)
        t0 = time.monotonic()
        await mon.open()  # the ACK itself is 0.3 s late
        assert time.monotonic() - t0 >= 0.25
        emu.wait_streaming(1.0)
        s = emu.publish(0.5, 100)
        assert not await mon.wait_seq(s, 0.1)
        assert await mon.wait_seq(s, 1.0)
        await mon.close()
    run(main())


def test_silence_goes_stale_and_request_is_resent(emu, caplog):
    async def main():
        mon = monitor(emu.port, stale_after_s=0.3)
        await mon.open()
        emu.wait_streaming(1.0)
        assert await mon.wait_seq(emu.publish(0.5, 100), 1.0)
        emu.set_silent(True)
        s = emu.publish(0.6, 100)
        assert not await mon.wait_seq(s, 0.8)
        assert mon.latest().seq == s - 1 and mon.age_s() > 0.7  # stale: no new sample
        assert emu.stats["requests_rx"] >= 2  # the driver re-requested on silence
        emu.set_silent(False)
        assert await mon.wait_seq(emu.publish(0.7, 100), 1.0)
        assert mon.latest().value == pytest.approx(0.7)
        await mon.close()
    with caplog.at_level(logging.WARNING, logger="claddaemon.adapters.bisvista"):
        run(main())
    assert sum("no valid sample" in r.message for r in caplog.records) == 1


def test_disconnect_detected_and_reconnect_resumes(emu, caplog):
    async def main():
        clock = Clock()
        mon = monitor(emu.port, now_min=clock)
        await mon.open()
        emu.wait_streaming(1.0)
        assert await mon.wait_seq(emu.publish(0.5, 100), 1.0)
        emu.vanish()
        for _ in range(100):
            if not mon.connected:
                break
            await asyncio.sleep(0.01)
        assert not mon.connected and mon.stats["disconnects"] == 1
        clock.t = 3.0
        s = emu.publish(0.6, 100)  # lost: the port is gone
        assert not await mon.wait_seq(s, 0.5)
        assert mon.latest().t == 0.0  # stale by its time stamp
        assert mon.stats["open_failures"] >= 2
        emu.reappear()
        assert os.readlink(emu.port) == emu.device_path  # the stable link is re-pointed
        assert await asyncio.to_thread(emu.wait_streaming, 2.0)  # request re-sent after reconnect
        s = emu.publish(0.7, 100)
        assert await mon.wait_seq(s, 1.0)
        assert mon.connected and mon.latest().t == 3.0 and mon.latest().seq == s
        await mon.close()
    with caplog.at_level(logging.INFO, logger="claddaemon.adapters.bisvista"):
        run(main())
    msgs = [r.message for r in caplog.records]
    assert sum("lost" in m for m in msgs) == 1
    assert sum("cannot open" in m for m in msgs) == 1  # one line per failure, not per retry
    assert sum("reconnected" in m for m in msgs) == 1


def test_open_absent_port_raises():
    async def main():
        with pytest.raises(DeviceDisconnected, match="cannot open serial port"):
            await monitor("/nonexistent/bisvista").open()
    run(main())


def test_open_without_answer_times_out():
    with BISVistaEmulator(ack_requests=False) as e:
        async def main():
            mon = monitor(e.port, open_timeout_s=0.3)
            with pytest.raises(DeviceTimeout, match="Vista Binary"):
                await mon.open()
            assert mon.latest() is None
        run(main())


def test_wait_seq_times_out(emu):
    async def main():
        mon = monitor(emu.port)
        await mon.open()
        t0 = time.monotonic()
        assert not await mon.wait_seq(0, 0.2)
        assert 0.15 < time.monotonic() - t0 < 0.6
        await mon.close()
    run(main())


def test_polled_sample_fn_at_requested_period():
    vals = iter(range(1000))
    with BISVistaEmulator(sample_fn=lambda: (next(vals) / 1000, 80.0), period_scale=0.05) as e:
        async def main():
            got = []
            mon = monitor(e.port, period_s=1, on_sample=got.append)
            await mon.open()
            await asyncio.sleep(0.5)
            await mon.close()
            assert 6 <= len(got) <= 14  # one per 50 ms
            assert [x.seq for x in got] == list(range(len(got)))
            assert [x.value for x in got] == pytest.approx([k / 1000 for k in range(len(got))])
        run(main())


def test_constructor_validates():
    with pytest.raises(ValueError):
        bv.BISVistaMonitor("/dev/null", marker="sef")
    with pytest.raises(ValueError):
        bv.BISVistaMonitor("/dev/null", period_s=2)


def test_long_false_header_is_given_up_after_stall(emu):
    async def main():
        mon = monitor(emu.port, stall_s=0.2)
        await mon.open()
        emu.wait_streaming(1.0)
        emu.inject("long_false_header")
        t0 = time.monotonic()
        s = emu.publish(0.55, 100)
        assert await mon.wait_seq(s, 2.0)  # held back by the fake 1000-byte candidate, then freed
        assert time.monotonic() - t0 >= 0.15
        assert mon.latest().value == pytest.approx(0.55) and mon.stats["truncated"] == 1
        await mon.close()
    run(main())


def _read_packets(ser, n, timeout=1.0):
    dec, got, end = bv.StreamDecoder(), [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < end:
        got += bv.iter_packets(dec.feed(ser.read(max(1, ser.in_waiting))))
    return got


def test_emulator_raw_client_once_request_and_naks(emu):
    import serial

    with serial.Serial(emu.port, 57600, timeout=0.05) as ser:
        emu.publish(0.42, 66.0, t_min=1.5)  # not streaming yet: kept as latest
        assert emu.stats["unrequested"] == 1
        ser.write(bv.build_data_packet(10, 0, bv.RequestProcessed(0, bv.PERIOD_ONCE)))
        ack, data = _read_packets(ser, 2)
        assert (ack.ptype, ack.seq) == (bv.TYPE_ACK, 10)
        _, pv = bv.parse_data_packet(data)
        assert pv.bsr == 420 and pv.sqi == 660 and pv.t_ms == 90_000
        assert not emu.streaming
        bad = bv.encode_packet(11, bv.TYPE_DATA, bv.encode_data(
            bv.DataMessage(4, bv.MSG_REQUEST_PROCESSED, 1, bytes([0, 7, 0]))))  # period 7 s
        ser.write(bad + bv.build_data_packet(12, 2, bv.UnknownMessage(0x6F, b"")))
        naks = _read_packets(ser, 2)
        assert [(p.ptype, p.seq) for p in naks] == [(bv.TYPE_NAK, 11), (bv.TYPE_NAK, 12)]
