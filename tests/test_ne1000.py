"""NE-1000 codec (property tests) and driver <-> emulator over real ptys and pyserial."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import time
from fractions import Fraction

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adapters import ne1000 as ne
from claddaemon.devices import DeviceDisconnected, DeviceError, DeviceTimeout, PumpAlarm
from sim_devices.ne1000_emulator import NE1000Emulator

LOGGER = "claddaemon.adapters.ne1000"

# ---------------------------------------------------------------------------
# strategies
# ---------------------------------------------------------------------------

numbers = st.floats(0, 9999.4, allow_nan=False).map(ne.format_number)
rate_texts = st.builds(lambda n, u: n + u, numbers, st.sampled_from(sorted(ne.RATE_UNITS)))
reply_data = st.one_of(
    st.just(""),
    st.sampled_from(sorted(ne.ERROR_REPLIES)),
    numbers,
    rate_texts,
    st.builds(lambda n, u: n + u, numbers, st.sampled_from(["UL", "ML"])),
    st.sampled_from(["UL", "ML", "INF", "WDR"]),
    st.builds(lambda a, b, u: f"I{a}W{b}{u}", numbers, numbers, st.sampled_from(["UL", "ML"])),
    st.builds(lambda m, a, b: f"NE{m}V{a}.{b}", st.sampled_from(["1000", "1002X", "300"]),
              st.integers(0, 99), st.integers(0, 999)),
)
ok_status = st.sampled_from(sorted(set(ne.STATUS_CHARS) - {"A"}))
replies = st.one_of(
    st.builds(ne.Reply, st.integers(0, 99), ok_status, reply_data),
    st.builds(ne.Reply, st.integers(0, 99), st.just("A"), st.sampled_from([f"?{c}" for c in ne.ALARM_CODES])),
)
commands = st.sampled_from(["", "VER", "DIA", "DIR", "RAT", "VOL", "DIS", "CLD", "RUN", "STP", "SAF", "PUR", "INF", "SIT"])
arg_text = st.text(alphabet="0123456789.ABCDEFGHIJKLMNOPQRSTUVWXYZ", max_size=12)
requests = st.builds(
    lambda a, c, x: ne.Request(a, c, x if c else ""), st.integers(0, 99), commands, arg_text
)
any_requests = st.builds(  # anything the encoder accepts, also odd arguments
    lambda a, c, x: ne.Request(a, c, x if c else ""),
    st.integers(0, 99),
    st.from_regex(r"\A[A-Z]{3}\Z") | st.just(""),
    st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=40),
)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    """Split data at the given (unsorted, possibly repeated) positions."""
    pos = sorted({c % (len(data) + 1) for c in cuts})
    out, prev = [], 0
    for p in pos + [len(data)]:
        out.append(data[prev:p])
        prev = p
    return out


def decode_all(dec, chunks) -> list:
    out = []
    for c in chunks:
        out += dec.feed(c)
    return out + dec.flush()


FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---------------------------------------------------------------------------
# numbers and rates
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "value,text",
    [(0, "0.000"), (0.1234, "0.123"), (9.9996, "10.00"), (12.345678, "12.35"), (780, "780.0"),
     (999.96, "1000"), (9999.4, "9999"), (47.7, "47.70"), (0.0004, "0.000")],
)
def test_format_number_examples(value, text):
    assert ne.format_number(value) == text


@pytest.mark.parametrize("bad", [-0.1, 9999.6, math.nan, math.inf, 1e9])
def test_format_number_rejects(bad):
    with pytest.raises(ValueError):
        ne.format_number(bad)


def _representable(w: Fraction) -> bool:
    for d in range(4):
        n = w * 10**d
        if n.denominator == 1:
            return w >= 0 and max(len(str(int(n))), d + 1) <= 4
    return False


@FAST
@given(st.floats(0, 9999.49, allow_nan=False))
def test_format_number_is_nearest_representable(x):
    s = ne.format_number(x)
    assert ne.is_representable(s) and _representable(Fraction(s))
    v, fx = Fraction(s), Fraction(x)
    assert abs(v - fx) <= ne.number_quantum(float(s)) / 2
    # brute force: the grid points around x at every number of decimals
    for d in range(4):
        for n in (math.floor(fx * 10**d), math.ceil(fx * 10**d)):
            w = Fraction(n, 10**d)
            if _representable(w):
                assert abs(w - fx) >= abs(v - fx)


@FAST
@given(numbers)
def test_number_round_trip(s):
    assert ne.format_number(ne.parse_number(s, strict=True)) == s


@FAST
@given(st.floats(0, 160, allow_nan=False))
def test_quantise_rate_finest_unit_and_nearest(ml_min):
    setting = ne.quantise_rate(ml_min)
    assert ne.is_representable(setting.value)
    assert abs(setting.ml_per_min - ml_min) <= setting.quantum_ml_per_min / 2 * (1 + 1e-9) + 1e-15
    for units, factor in ne.RATE_UNITS.items():
        try:
            other = ne.format_number(ml_min * factor)
        except ValueError:
            continue
        assert ne.number_quantum(float(other)) / factor >= Fraction(setting.quantum_ml_per_min) * (1 - Fraction(1, 10**9))
    assert ne.parse_rate(setting.text) == setting
    assert ne.rates_match(setting, ne.parse_rate(setting.text))


@pytest.mark.parametrize(
    "mg_min,text",
    [(0, "0.000UH"), (7.95, "795.0UM"), (1.0, "6.000MH"), (20, "2.000MM"), (130, "780.0MH"), (100, "600.0MH")],
)
def test_propofol_rate_settings(mg_min, text):
    assert ne.rate_setting_for_mg_min(mg_min, 10.0).text == text


def test_pinned_units():
    assert ne.quantise_rate(0.795, "MH").text == "47.70MH"
    assert ne.rate_setting_for_mg_min(130, 10.0, "MM").text == "13.00MM"
    with pytest.raises(ValueError):
        ne.quantise_rate(20.0, "UM")  # 20000 uL/min does not fit 4 digits


def test_mg_to_ml_conversion():
    assert ne.mg_min_to_ml_min(7.95, 10.0) == pytest.approx(0.795)
    assert ne.ml_min_to_mg_min(0.795, 20.0) == pytest.approx(15.9)
    with pytest.raises(ValueError):
        ne.mg_min_to_ml_min(1.0, 0.0)


def test_propofol_range_resolution_is_fine():
    """0-130 mg/min at 10 mg/mL: the rounding error stays below 0.05 % of the rate (above 0.01 mg/min)."""
    for k in range(1, 13001):
        mg = k / 100
        got = ne.rate_setting_for_mg_min(mg).ml_per_min * 10
        assert abs(got - mg) <= 5e-4 * mg + 1e-12


def test_rates_match_tolerates_units_but_not_errors():
    a = ne.RateSetting("47.70", "MH")
    assert ne.rates_match(a, ne.RateSetting("795.0", "UM"))
    assert not ne.rates_match(a, ne.RateSetting("47.80", "MH"))


# ---------------------------------------------------------------------------
# framing
# ---------------------------------------------------------------------------


def test_crc_is_xmodem():
    assert ne.crc16_xmodem(b"123456789") == 0x31C3


def test_basic_request_and_reply_bytes():
    assert ne.encode_request(0, "RAT", "12.5MH") == b"0RAT12.5MH\r"
    assert ne.encode_request(12) == b"12\r"
    assert ne.decode_reply(b"\x0200S\x03") == ne.Reply(0, "S", "")
    r = ne.decode_reply(b"\x0207I47.70MH\x03")
    assert (r.address, r.status, r.data, r.moving) == (7, "I", "47.70MH", True)


def test_safe_packet_layout():
    pkt = ne.encode_request(0, "RUN", safe=True)
    data = b"0RUN"
    assert pkt[0] == ne.STX and pkt[1] == len(data) + 4 and pkt[2:6] == data
    assert int.from_bytes(pkt[6:8], "big") == ne.crc16_xmodem(data) and pkt[-1] == ne.ETX
    assert ne.decode_safe_packet(pkt) == data
    rep = ne.encode_reply(0, "S", "?OOR", safe=True)
    assert ne.decode_reply(rep, safe=True) == ne.Reply(0, "S", "?OOR", True)
    bad = bytearray(rep)
    bad[4] ^= 0x20
    with pytest.raises(ne.BadCRC):
        ne.decode_reply(bytes(bad), safe=True)
    with pytest.raises(ne.TruncatedFrame):
        ne.decode_reply(rep[:-2], safe=True)


def test_alarm_and_error_parsing():
    a = ne.decode_reply(b"\x0200A?S\x03")
    assert a.alarm == "S" and a.error is None
    with pytest.raises(PumpAlarm) as ei:
        ne.raise_for_reply(a)
    assert ei.value.code == "S"
    for code, cls in ne.ERROR_REPLIES.items():
        r = ne.decode_reply(f"\x0200S{code}\x03".encode())
        assert r.error == code and r.alarm is None
        with pytest.raises(cls) as ei:
            ne.raise_for_reply(r)
        assert ei.value.code == code and isinstance(ei.value, ne.PumpCommandError)
        assert isinstance(ei.value, DeviceError)
    for junk in (b"\x0200A\x03", b"\x0200A?X\x03", b"\x0200S?S\x03", b"\x0200Q\x03", b"\x020S\x03"):
        with pytest.raises(ne.MalformedReply):
            ne.decode_reply(junk)


def test_payload_parsers():
    d = ne.parse_dis("I1.234W0.050ML")
    assert (d.infused_ml, d.withdrawn_ml) == (1.234, 0.05)
    assert ne.parse_dis("I123.4W0.000UL").infused_ml == pytest.approx(0.1234)
    assert ne.parse_ver("NE1000V3.928") == ne.Version("1000", "3.928")
    assert ne.parse_rate("12.34MH").ml_per_min == pytest.approx(12.34 / 60)
    for bad, fn in (("I1W2XX", ne.parse_dis), ("XE1000V1", ne.parse_ver), ("12.3QQ", ne.parse_rate)):
        with pytest.raises(ValueError):
            fn(bad)


@FAST
@given(numbers, numbers, st.sampled_from(["UL", "ML"]))
def test_dis_round_trip(a, b, u):
    d = ne.parse_dis(ne.format_dis(float(a), float(b), u))
    assert (d.infused, d.withdrawn, d.units) == (float(a), float(b), u)


@FAST
@given(replies, st.booleans())
def test_reply_round_trip(reply, safe):
    reply = ne.Reply(reply.address, reply.status, reply.data, safe)
    frame = reply.encode()
    assert ne.decode_reply(frame, safe) == reply
    assert ne.ReplyDecoder(safe).feed(frame) == [reply]


@FAST
@given(requests, st.booleans())
def test_request_round_trip(req, safe):
    frame = req.encode(safe)
    assert ne.RequestDecoder(safe).feed(frame) == [req]
    assert ne.parse_request(req.payload) == req


@FAST
@given(st.lists(replies, max_size=6), st.booleans(), st.lists(st.integers(0, 400), max_size=8))
def test_stream_of_replies_any_chunking(reps, safe, cuts):
    reps = [ne.Reply(r.address, r.status, r.data, safe) for r in reps]
    data = b"".join(r.encode() for r in reps)
    assert decode_all(ne.ReplyDecoder(safe), chunked(data, cuts)) == reps


@FAST
@given(st.lists(st.tuples(st.binary(max_size=20), replies), max_size=5), st.binary(max_size=20),
       st.booleans(), st.lists(st.integers(0, 400), max_size=8))
def test_decoder_resynchronises_after_garbage(parts, tail, safe, cuts):
    """Valid replies survive any garbage around them: they come out in order (garbage may add errors)."""
    want = [ne.Reply(r.address, r.status, r.data, safe) for _, r in parts]
    data = b"".join(g + ne.Reply(r.address, r.status, r.data, safe).encode() for g, r in parts) + tail
    got = [x for x in decode_all(ne.ReplyDecoder(safe), chunked(data, cuts)) if isinstance(x, ne.Reply)]
    it = iter(got)
    assert all(any(w == g for g in it) for w in want), (want, got)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300), st.booleans(), st.lists(st.integers(0, 400), max_size=8))
def test_any_bytes_yield_replies_or_typed_errors(data, safe, cuts):
    dec = ne.ReplyDecoder(safe)
    items = decode_all(dec, chunked(data, cuts))
    for item in items:
        assert isinstance(item, (ne.Reply, ne.NE1000ProtocolError))
        assert isinstance(item, DeviceError)
        if isinstance(item, ne.Reply):
            ne.validate_reply(item.address, item.status, item.data)
    assert dec.pending == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.booleans(), st.lists(st.integers(0, 400), max_size=8))
def test_any_bytes_to_request_decoder(data, safe, cuts):
    dec = ne.RequestDecoder(safe)
    for c in chunked(data, cuts):
        for item in dec.feed(c):
            assert isinstance(item, (ne.Request, ne.NE1000ProtocolError))


@settings(max_examples=300, deadline=None)
@given(st.lists(any_requests, min_size=1, max_size=4), st.booleans(), st.booleans())
def test_reply_decoder_never_yields_a_command(reqs, req_safe, dec_safe):
    data = b"".join(r.encode(req_safe) for r in reqs)
    items = decode_all(ne.ReplyDecoder(dec_safe), [data])
    assert not any(isinstance(i, ne.Reply) for i in items)


def test_decoder_error_types():
    dec = ne.ReplyDecoder(safe=True)
    good = ne.encode_reply(0, "S", safe=True)
    bad = bytearray(good)
    bad[-2] ^= 1
    items = dec.feed(b"xx" + bytes(bad) + good)
    assert [type(i) for i in items] == [ne.GarbageBytes, ne.BadCRC, ne.Reply]
    assert dec.feed(good[:5]) == [] and dec.pending == 5
    assert [type(i) for i in dec.flush()] == [ne.TruncatedFrame]
    basic = ne.ReplyDecoder()
    items = basic.feed(b"\x0200I12" + b"\x0200S\x03" + b"\x02" + b"9" * 80)
    assert [type(i) for i in items] == [ne.TruncatedFrame, ne.Reply, ne.MalformedFrame]


# ---------------------------------------------------------------------------
# driver <-> emulator
# ---------------------------------------------------------------------------


class Clock:
    """Simulated session clock (min)."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def arun(fn):
    """Run an async test function with asyncio.run (no plugin needed)."""

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        return asyncio.run(asyncio.wait_for(fn(*a, **kw), 30))

    return wrapper


@contextlib.asynccontextmanager
async def rig(safe_mode_s=5, emu_kw=None, open_=True, **kw):
    clock = Clock()
    rates: list[float] = []
    # volume follows the simulated clock; the safe-mode watchdog the wall clock (as the keep-alive)
    emu_kw = {"now_min": clock, "on_rate": rates.append, "safe_clock_s": time.monotonic, **(emu_kw or {})}
    emu = NE1000Emulator(**emu_kw).start()
    kw.setdefault("timeout_s", 0.25)
    kw.setdefault("reconnect_backoff_s", (0.05, 0.1, 0.2))
    kw.setdefault("u_max_mg_min", 79.5)  # the nominal patient's (1 mg/kg/min): rate unit UM
    pump = ne.NE1000Pump(emu.port, safe_mode_s=safe_mode_s, **kw)
    try:
        if open_:
            await pump.open()
        yield emu, pump, clock, rates
    finally:
        await pump.close()
        emu.stop()


async def wait_for(cond, timeout=10.0):
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


@pytest.mark.parametrize("safe", [0, 5])
@arun
async def test_open_configures_pump(safe):
    async with rig(safe_mode_s=safe, syringe_diameter_mm=14.57) as (emu, pump, _, _):
        assert pump.connected and pump.version == ne.Version("1000", "3.93")
        assert emu.diameter_mm == 14.57 and emu.direction == "INF" and emu.safe_s == safe
        cmds = [(r.command, r.args) for r in emu.requests]
        saf = ("SAF", str(safe))
        assert cmds == [saf, saf, ("VER", ""), ("DIR", "INF"), ("DIR", ""), ("DIA", ""), ("DIA", "14.57"),
                        ("DIA", ""), ("VOL", "0"), ("VOL", ""), ("CLD", "INF"), ("CLD", "WDR"), ("DIS", ""),
                        ("RAT", "")]  # SAF twice: the power-on alarm R answered the first
        assert pump.safe_mode_active == bool(safe)
        assert pump.reply_timeouts == 0  # found at once, in either mode
        assert [k for k, _ in pump.device_events] == ["pump_power_on_alarm"]
        n = emu.safe_packets
        await pump.status()
        assert emu.safe_packets == (n + 3 if safe else n)  # status poll, RAT, DIS all safe-framed


@pytest.mark.parametrize("safe", [0, 5])
@arun
async def test_set_rate_round_trip(safe):
    async with rig(safe_mode_s=safe) as (emu, pump, clock, rates):
        st_ = await pump.set_rate(7.95)
        assert st_.running and st_.alarm is None and st_.rate == pytest.approx(7.95)
        assert (emu.rate_value, emu.rate_units) == ("795.0", "UM") and emu.running
        assert rates == [pytest.approx(0.795)]
        assert [r.command for r in emu.requests[-4:]] == ["RAT", "RUN", "RAT", "DIS"]
        # already running: no RUN, rate changes at once
        st_ = await pump.set_rate(40)
        assert st_.rate == pytest.approx(40) and rates[-1] == pytest.approx(4.0)
        assert [r.command for r in emu.requests[-3:]] == ["RAT", "RAT", "DIS"]


@arun
async def test_rate_rounding_and_readback():
    async with rig(concentration_mg_ml=20.0) as (emu, pump, _, rates):
        want = 12.3456789
        st_ = await pump.set_rate(want)
        setting = ne.rate_setting_for_mg_min(want, 20.0, pump.rate_units)
        assert pump.last_setting == setting
        assert st_.rate == pytest.approx(setting.ml_per_min * 20.0)
        assert abs(st_.rate - want) <= setting.quantum_ml_per_min * 20.0 / 2 + 1e-12
        assert emu.applied_ml_min == pytest.approx(setting.ml_per_min)


@arun
async def test_volume_follows_emulator_clock_and_stop():
    async with rig() as (emu, pump, clock, rates):
        await pump.set_rate(60)  # 6 mL/min
        clock.t += 2.0
        st_ = await pump.status()
        assert st_.running and st_.volume_ml == pytest.approx(12.0) and st_.rate == pytest.approx(60)
        st_ = await pump.stop()
        assert not st_.running and st_.rate == 0 and not emu.running and rates[-1] == 0.0
        clock.t += 5.0
        st_ = await pump.status()
        assert st_.volume_ml == pytest.approx(12.0) and not st_.running and st_.rate == 0.0
        await pump.set_rate(30)
        st_ = await pump.set_rate(0)  # 0 = stop
        assert not st_.running and not emu.running


@arun
async def test_volume_in_microlitres():
    async with rig() as (emu, pump, clock, _):
        await pump.command("VOL", "UL")
        await pump.set_rate(1.0)  # 0.1 mL/min
        clock.t += 1.5
        assert (await pump.command("DIS", expect="dis")).data == "I150.0W0.000UL"
        assert (await pump.status()).volume_ml == pytest.approx(0.15)


@arun
async def test_every_command_round_trip():
    async with rig() as (emu, pump, _, _):
        assert (await pump.command("VER", expect="ver")).data == "NE1000V3.93"
        assert (await pump.command("DIA", expect="number")).data == "26.59"
        await pump.command("DIA", "20.1")
        assert emu.diameter_mm == 20.1
        assert (await pump.command("DIR", expect="dir")).data == "INF"
        await pump.command("RAT", "1.5MM")
        assert (await pump.command("RAT", expect="rate")).data == "1.5MM"
        await pump.command("VOL", "5")
        assert (await pump.command("VOL", expect="volume")).data == "5.000ML"
        assert (await pump.command("RUN")).status == "I"
        assert (await pump.command("STP")).status == "S"
        assert (await pump.command("DIS", expect="dis")).data == "I0.000W0.000ML"
        await pump.command("CLD", "INF")
        assert (await pump.command("SAF", expect="number")).data == "5"
        assert (await pump.command("")).data == ""


@arun
async def test_volume_target_stops_pump():
    async with rig() as (emu, pump, clock, rates):
        await pump.command("VOL", "1")
        await pump.set_rate(10)  # 1 mL/min
        clock.t += 3
        st_ = await pump.status()
        assert not st_.running and st_.volume_ml == pytest.approx(1.0) and rates[-1] == 0.0


@arun
async def test_rate_mismatch_raises():
    async with rig() as (emu, pump, _, _):
        emu.set_rate_mismatch(1.1)
        with pytest.raises(ne.RateMismatch) as ei:
            await pump.set_rate(7.95)
        assert ei.value.requested.text == "795.0UM" and ei.value.readback.text == "874.5UM"
        emu.set_rate_mismatch(None)
        assert (await pump.set_rate(7.95)).rate == pytest.approx(7.95)


@pytest.mark.parametrize("code", ["?", "?NA", "?OOR", "?IGN", "?COM"])
@arun
async def test_error_reply_maps_to_typed_exception(code):
    async with rig(retries=2) as (emu, pump, _, _):
        emu.force_error(code, n=3)
        with pytest.raises(ne.ERROR_REPLIES[code]) as ei:
            await pump.set_rate(5)
        assert ei.value.code == code and isinstance(ei.value, ne.PumpCommandError)
        emu.clear_faults()
        assert (await pump.set_rate(5)).running


@arun
async def test_com_error_is_retried():
    async with rig(retries=2) as (emu, pump, _, _):
        emu.force_error("?COM", n=2)
        assert (await pump.set_rate(5)).running


@arun
async def test_natural_error_replies():
    async with rig() as (emu, pump, _, _):
        with pytest.raises(ne.PumpOutOfRange):
            await pump.set_rate(20000)  # 2000 mL/min: beyond the syringe's speed
        with pytest.raises(ne.PumpUnknownCommand):
            await pump.command("XYZ")
        await pump.set_rate(10)
        with pytest.raises(ne.PumpNotApplicable):
            await pump.command("DIA", "20")


@pytest.mark.parametrize("code", sorted(ne.ALARM_CODES))
@arun
async def test_alarm_reply_raises_once_and_pump_stops(code):
    async with rig() as (emu, pump, _, rates):
        await pump.set_rate(10)
        emu.raise_alarm(code)
        assert not emu.running and rates[-1] == 0.0
        with pytest.raises(PumpAlarm) as ei:
            await pump.set_rate(10)
        assert ei.value.code == code
        assert (await pump.status()).alarm is None  # reported once
        assert (await pump.set_rate(10)).running  # an explicit command resumes


@arun
async def test_alarm_seen_by_status_and_stop():
    async with rig() as (emu, pump, _, _):
        await pump.set_rate(10)
        emu.raise_alarm("S")
        st_ = await pump.status()
        assert st_.alarm == "S" and not st_.running and st_.rate == 0.0
        await pump.set_rate(10)
        emu.raise_alarm("O")
        st_ = await pump.stop()
        assert st_.alarm == "O" and not st_.running


@arun
async def test_alarm_reset_reconfigures():
    async with rig() as (emu, pump, _, _):
        emu.diameter_mm = 10.0  # as if the pump had lost its settings
        emu.raise_alarm("R")
        st_ = await pump.status()
        assert st_.alarm == "R"
        await pump.status()  # the next exchange re-sends the configuration first
        assert emu.diameter_mm == 26.59


@arun
async def test_keepalive_in_safe_mode():
    # emulator on the wall clock, safe mode 1 s -> keep-alive every 0.5 s
    async with rig(safe_mode_s=2) as (emu, pump, _, _):  # keep-alive every 1 s
        await pump.set_rate(10)
        n0 = len(emu.requests)
        await asyncio.sleep(3.3)
        assert emu.alarm is None and emu.running
        polls = [r for r in emu.requests[n0:] if r.command == ""]
        assert len(polls) >= 2 and pump.keepalives_sent >= 2
        assert (await pump.status()).alarm is None


@arun
async def test_keepalive_delivers_alarm_later():
    async with rig(safe_mode_s=1) as (emu, pump, _, _):
        await pump.set_rate(10)
        emu.raise_alarm("E")
        await wait_for(lambda: emu.alarm is None, 5)  # a keep-alive poll got it
        assert (await pump.status()).alarm == "E"
        assert (await pump.status()).alarm is None


@arun
async def test_safe_mode_timeout_alarm_when_keepalives_stop():
    async with rig(safe_mode_s=2, emu_kw={"safe_clock_s": None}) as (emu, pump, clock, rates):
        await pump.set_rate(10)
        await pump.close()  # running pump: left in safe mode, keep-alives stop
        assert emu.safe_s == 2 and emu.running
        clock.t += 1.5 / 60
        emu.tick()
        assert emu.alarm is None
        clock.t += 1.0 / 60
        await wait_for(lambda: emu.alarm == "T", 5)
        assert not emu.running and rates[-1] == 0.0
        # a new driver finds the pump in safe mode, and gets the alarm
        p2 = ne.NE1000Pump(emu.port, safe_mode_s=2, timeout_s=0.25)
        await p2.open()
        try:
            assert p2.safe_mode_active
            st_ = await p2.status()
            assert st_.alarm == "T" and not st_.running
        finally:
            await p2.close()


@arun
async def test_close_takes_stopped_pump_out_of_safe_mode_and_is_idempotent():
    async with rig(safe_mode_s=3) as (emu, pump, _, _):
        await pump.close()
        await pump.close()
        assert emu.safe_s == 0
        with pytest.raises(DeviceDisconnected):
            await pump.status()


@arun
async def test_basic_driver_takes_pump_out_of_safe_mode():
    async with rig(safe_mode_s=4) as (emu, pump, _, _):
        await pump.set_rate(5)
        await pump.close()  # running: stays in safe mode
        p2 = ne.NE1000Pump(emu.port, safe_mode_s=0, timeout_s=0.25)
        await p2.open()
        try:
            assert emu.safe_s == 0 and not p2.safe_mode_active
            assert (await p2.status()).running
        finally:
            await p2.close()


@pytest.mark.parametrize("safe", [0, 5])
@arun
async def test_disconnect_and_reconnect(safe, caplog):
    caplog.set_level(logging.INFO, LOGGER)
    async with rig(safe_mode_s=safe) as (emu, pump, clock, _):
        await pump.set_rate(10)
        emu.vanish()
        t0 = time.monotonic()
        with pytest.raises(DeviceDisconnected):
            await pump.status()
        assert time.monotonic() - t0 < 2.0
        for _ in range(3):  # while down: prompt DeviceDisconnected
            t1 = time.monotonic()
            with pytest.raises(DeviceDisconnected):
                await pump.set_rate(10)
            assert time.monotonic() - t1 < 0.5
        await asyncio.sleep(0.4)  # a few reopen attempts fail
        lost = [r for r in caplog.records if "link lost" in r.getMessage()]
        failed = [r for r in caplog.records if "reconnect attempt" in r.getMessage()]
        assert len(lost) == 1 and lost[0].levelno == logging.ERROR
        assert failed and all(r.levelno == logging.WARNING for r in failed)
        assert all(r.name == LOGGER for r in lost + failed)
        emu.reappear()
        await wait_for(lambda: pump.connected, 10)
        assert any("reconnected" in r.getMessage() for r in caplog.records)
        clock.t += 1.0
        st_ = await pump.status()  # pump state survived: still infusing
        assert st_.running and st_.rate == pytest.approx(10) and st_.volume_ml == pytest.approx(1.0)
        assert (await pump.set_rate(20)).rate == pytest.approx(20)


@arun
async def test_vanish_detected_while_idle():
    async with rig(safe_mode_s=0) as (emu, pump, _, _):
        emu.vanish()
        await wait_for(lambda: not pump.connected, 5)
        emu.reappear()
        await wait_for(lambda: pump.connected, 10)
        assert (await pump.status()).alarm is None


@pytest.mark.parametrize("fault", ["drop_replies", "corrupt_crc", "bit_errors", "truncate_replies",
                                   "garbage_replies", "send_garbage"])
@arun
async def test_corrupt_replies_are_retried(fault):
    async with rig(safe_mode_s=5, retries=2) as (emu, pump, _, _):
        await pump.set_rate(10)
        getattr(emu, fault)()
        st_ = await pump.status()
        assert st_.running and st_.rate == pytest.approx(10)
        assert (await pump.set_rate(12)).rate == pytest.approx(12)


@arun
async def test_basic_mode_faults_retried():
    async with rig(safe_mode_s=0, retries=2) as (emu, pump, _, _):
        for fault in ("drop_replies", "corrupt_crc", "truncate_replies"):
            getattr(emu, fault)()
            assert (await pump.set_rate(10)).running


@arun
async def test_slow_and_silent_pump():
    async with rig(timeout_s=0.3, retries=0) as (emu, pump, _, _):
        emu.set_reply_delay(0.05)
        assert (await pump.set_rate(10)).running
        emu.set_reply_delay(0.6)
        with pytest.raises(DeviceTimeout):
            await pump.status()
        emu.set_reply_delay(0)
        emu.set_silent(True)
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout):
            await pump.status()
        assert time.monotonic() - t0 < 5
        emu.set_silent(False)
        await asyncio.sleep(0.7)  # the late replies drain
        st_ = await pump.status()  # re-probes and recovers
        assert st_.running


@arun
async def test_concurrent_calls_are_serialised():
    async with rig() as (emu, pump, _, _):
        results = await asyncio.gather(pump.set_rate(10), pump.status(), pump.status(), pump.set_rate(20))
        assert results[-1].rate == pytest.approx(20) and emu.applied_ml_min == pytest.approx(2.0)


@arun
async def test_wrong_address_and_missing_port():
    async with rig(address=3, open_=False) as (emu, pump, _, _):
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="check address"):
            await pump.open()
        assert time.monotonic() - t0 < 5 and not pump.connected
    p = ne.NE1000Pump("/nonexistent/ttyNE", timeout_s=0.2)
    with pytest.raises(DeviceDisconnected, match="cannot open port"):
        await p.open()
    await p.close()


@arun
async def test_other_address_pump():
    async with rig(address=42, emu_kw={"address": 42}) as (emu, pump, _, _):
        assert (await pump.set_rate(3)).running and emu.requests[-1].address == 42


def test_constructor_validation():
    for kw in ({"address": 100}, {"concentration_mg_ml": 0}, {"safe_mode_s": 300},
               {"syringe_diameter_mm": 90}, {"safe_mode_s": 1.5}):
        with pytest.raises(ValueError):
            ne.NE1000Pump("/dev/null", **kw)


@arun
async def test_set_rate_rejects_bad_values():
    async with rig() as (_, pump, _, _):
        for bad in (-1.0, math.nan, math.inf):
            with pytest.raises(ValueError):
                await pump.set_rate(bad)


@arun
async def test_emulator_answers_invalid_packets():
    """Raw bytes straight to the emulator: ?COM for a bad safe packet, ? for a bad basic line."""
    import os

    with NE1000Emulator(safe_clock_s=time.monotonic, power_on_alarm=False) as emu:
        fd = os.open(emu.port, os.O_RDWR | os.O_NOCTTY)
        try:
            dec = ne.ReplyDecoder(safe=None)  # SAF replies come in the new mode's framing

            async def ask(data: bytes) -> ne.Reply:
                os.write(fd, data)
                t_end = time.monotonic() + 5
                while time.monotonic() < t_end:
                    await asyncio.sleep(0.01)
                    try:
                        chunk = os.read(fd, 256)
                    except BlockingIOError:
                        continue
                    got = [x for x in dec.feed(chunk) if isinstance(x, ne.Reply)]
                    if got:
                        return got[0]
                raise AssertionError("no reply")

            os.set_blocking(fd, False)
            assert (await ask(b"0R\r")).error == "?"
            r = await ask(b"0SAF5\r")
            assert r.data == "" and r.safe
            pkt = bytearray(ne.encode_request(0, "RUN", safe=True))
            pkt[-2] ^= 1
            assert (await ask(bytes(pkt))).error == "?COM"
            r = await ask(ne.encode_request(0, "SAF", "0", safe=True))
            assert r.data == "" and not r.safe
            assert emu.safe_s == 0 and emu.bad_packets == 2
        finally:
            os.close(fd)


@pytest.mark.parametrize("huge", [1e10, 5.991121681277696e224, 1.7e308])
def test_format_number_huge_values_raise_value_error(huge):
    """Regression (found by benchmarks/fuzz_ne1000.py): Decimal.quantize raised InvalidOperation."""
    with pytest.raises(ValueError):
        ne.format_number(huge)
    with pytest.raises(ValueError):
        ne.quantise_rate(huge)


def test_request_decoder_overlong_args_is_typed_error():
    """Regression (found by atheris): Request() raised ValueError through parse_request."""
    line = b"12RAT" + b"A" * 45 + b"\r"
    assert [type(i) for i in ne.RequestDecoder().feed(line)] == [ne.MalformedRequest]
    with pytest.raises(ne.MalformedRequest):
        ne.parse_request(line[:-1])


@arun
async def test_driver_with_pinned_units():
    async with rig(rate_units="MH") as (emu, pump, _, _):
        assert (await pump.set_rate(7.95)).rate == pytest.approx(7.95)
        assert (emu.rate_value, emu.rate_units) == ("47.70", "MH")
