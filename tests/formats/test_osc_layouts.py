"""OSC output layouts (typed, flat, channels) and the rate cap: literal bytes, decoded by python-osc and by liblo's
oscdump (independent peers), NaN markers, chunking and bundling at the size limit."""

from __future__ import annotations

import numpy as np
import pytest
from osc_peers import oscdump  # noqa: F401  (the fixture)
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage
from pythonosc.osc_packet import OscPacket

from streamer.errors import UsageError
from streamer.formats import osc
from streamer.formats.osc_layouts import (
    LAYOUTS,
    ChannelsLayout,
    FlatLayout,
    RateCap,
    TypedLayout,
    make_layout,
    performer_prefix,
)
from streamer.rigs import load_rig

RIG = load_rig("streamer-face")
MARKERS = RIG.marker_set("animface").names          # the 41 AnimFace markers
CHANNELS = RIG.channels                              # the rig's channels


def frame_values(seed=0):
    rng = np.random.default_rng(seed)
    markers = rng.normal(scale=100.0, size=(len(MARKERS), 3))
    markers[[3, 17]] = np.nan                        # two missing markers
    contractions = rng.uniform(-1.0, 3.0, size=len(CHANNELS))
    return markers, contractions


def f32(values):
    return np.asarray(values, dtype=np.float32).astype(np.float64)


def messages_of(datagram):
    """python-osc's reading of one datagram: [(address, params)]."""
    if OscBundle.dgram_is_bundle(datagram):
        return [(m.address, list(m.params)) for m in OscBundle(datagram)]
    message = OscMessage(datagram)
    return [(message.address, list(message.params))]


def test_flat_frame_bytes_written_out():
    layout = FlatLayout(("A", "B"), ())
    markers = np.array([[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan]])
    expected = (b"/streamer/markers\x00\x00\x00"          # address, NUL, padding to 20
                b",ifffffff\x00\x00\x00"                   # i frame, f time, 6 f; NUL, padding to 12
                b"\x00\x00\x00\x03"                        # frame 3
                b"\x3f\xc0\x00\x00"                        # time 1.5 as float32
                b"\x3f\x80\x00\x00\x40\x00\x00\x00\x40\x40\x00\x00"   # 1, 2, 3
                + b"\x7f\xc0\x00\x00" * 3)                 # the missing marker: quiet NaNs
    assert layout.markers(3, 1.5, markers) == [expected]
    assert layout.muscles(3, 1.5, []) == []            # no channels, no muscle messages


def test_channels_frame_bytes_written_out():
    layout = ChannelsLayout((), ("jaw",), prefix="/streamer/ann")
    expected_frame = b"/streamer/ann/frame\x00" b",if\x00" b"\x00\x00\x00\x07" b"\x3e\x80\x00\x00"
    expected_jaw = b"/streamer/ann/muscles/jaw\x00\x00\x00" b",f\x00\x00" b"\x3e\x80\x00\x00"
    expected = (b"#bundle\x00" b"\x00\x00\x00\x00\x00\x00\x00\x01"   # bundle, timetag 1 ("immediately")
                + len(expected_frame).to_bytes(4, "big") + expected_frame
                + len(expected_jaw).to_bytes(4, "big") + expected_jaw)
    assert layout.muscles(7, 0.25, [0.25]) == [expected]


def test_typed_markers_literal_layout():
    [datagram] = TypedLayout(["a"]).markers(5, 0.25, np.array([[1.0, -2.0, np.nan]]))
    assert datagram == (
        b"/streamer/markers\x00\x00\x00"         # 17 chars + NUL padded to 20
        b",idfff\x00\x00"
        b"\x00\x00\x00\x05"
        b"\x3f\xd0\x00\x00\x00\x00\x00\x00"      # 0.25
        b"\x3f\x80\x00\x00\xc0\x00\x00\x00\x7f\xc0\x00\x00")


def test_typed_41_markers_fit_one_datagram_and_python_osc_reads_it():
    values = np.random.default_rng(1).normal(size=(41, 3)) * 100
    [datagram] = TypedLayout([f"m{i}" for i in range(41)]).markers(123456, 2057.125, values)
    assert len(datagram) <= osc.MAX_DATAGRAM
    message = OscMessage(datagram)
    assert message.address == "/streamer/markers"
    assert message.params[0] == 123456 and message.params[1] == 2057.125
    np.testing.assert_array_equal(np.array(message.params[2:]), values.reshape(-1).astype(np.float32))


@pytest.mark.parametrize("n_elements, width", [(200, 3), (1000, 1), (95, 3), (94, 3), (367, 1), (366, 1)])
def test_typed_large_frames_split_into_chunks_that_reassemble(n_elements, width):
    values = np.arange(n_elements * width, dtype=np.float64).reshape(n_elements, width) + 0.5
    names = [f"e{i}" for i in range(n_elements)]
    if width == 3:
        address, datagrams = osc.OUT_MARKERS, TypedLayout(names).markers(9, 1.5, values)
    else:
        address, datagrams = osc.OUT_MUSCLES, TypedLayout((), names).muscles(9, 1.5, values.reshape(-1))
    assert all(len(d) <= osc.MAX_DATAGRAM for d in datagrams)
    got = np.full(n_elements * width, np.nan)
    whole_size = (len(address) // 4 + 1) * 4 + ((n_elements * width + 2 + 1 + 4) & ~3) + 12 + 4 * n_elements * width
    if whole_size <= osc.MAX_DATAGRAM:  # fits: one plain message, no chunks
        assert len(datagrams) == 1
        message = OscMessage(datagrams[0])
        assert message.address == address
        got[:] = message.params[2:]
    else:
        assert len(datagrams) >= 2
        for datagram in datagrams:  # read with python-osc, by the documented chunk layout
            message = OscMessage(datagram)
            assert message.address == address + "/chunk"
            number, time, first, total, *chunk = message.params
            assert (number, time, total) == (9, 1.5, n_elements)
            got[first * width:first * width + len(chunk)] = chunk
    np.testing.assert_array_equal(got, values.reshape(-1))


def test_names_split_and_reassemble():
    names = [f"marker_number_{i:03d}" for i in range(150)]
    datagrams = osc.encode_names(osc.OUT_MARKER_NAMES, names)
    assert len(datagrams) > 1 and all(len(d) <= osc.MAX_DATAGRAM for d in datagrams)
    got = [None] * len(names)
    for datagram in datagrams:
        message = OscMessage(datagram)
        assert message.address == osc.OUT_MARKER_NAMES + "/chunk"
        first, total, *chunk = message.params
        assert total == len(names)
        got[first:first + len(chunk)] = chunk
    assert got == names
    [single] = osc.encode_names(osc.OUT_MARKER_NAMES, names[:5])
    assert OscMessage(single).params == names[:5]


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_python_osc_reads_every_layout_with_a_performer_prefix(name):
    markers, contractions = frame_values()
    prefix = performer_prefix("ann")
    assert prefix == "/streamer/ann"
    layout = make_layout(name, MARKERS, CHANNELS, prefix=prefix)
    marker_grams = layout.markers(41, 1234.5678, markers)
    muscle_grams = layout.muscles(41, 1234.5678, contractions)
    for datagram in marker_grams + muscle_grams + layout.names():
        assert len(datagram) <= osc.MAX_DATAGRAM
        assert OscPacket(datagram).messages                       # a valid packet for python-osc
    got_markers = np.full((len(MARKERS), 3), -1.0)
    got_contractions = np.full(len(CHANNELS), -1.0)
    decoded = [m for d in marker_grams + muscle_grams for m in messages_of(d)]
    for address, params in decoded:
        assert address.startswith(prefix + "/")
        if name == "channels":
            if address == prefix + "/frame":
                assert params[0] == 41 and params[1] == pytest.approx(1234.5678, abs=1e-4)  # float32 time
            elif address.startswith(prefix + "/markers/"):
                got_markers[MARKERS.index(address.rsplit("/", 1)[1])] = params
            else:
                (got_contractions[CHANNELS.index(address.rsplit("/", 1)[1])],) = params
            continue
        assert address in (prefix + "/markers", prefix + "/muscles")
        assert params[0] == 41
        if name == "typed":
            assert params[1] == 1234.5678                           # d: the time exactly
        else:
            assert all(isinstance(p, (int, float)) for p in params)  # flat: i and f only
            assert params[1] == pytest.approx(1234.5678, abs=1e-4)
        (got_markers if address.endswith("markers") else got_contractions).flat[:] = params[2:]
    np.testing.assert_array_equal(got_markers, f32(markers))    # NaN where missing, float32 values exactly
    np.testing.assert_array_equal(got_contractions, f32(contractions))
    names = [m for d in layout.names() for m in messages_of(d)]
    assert names == [(prefix + "/markers/names", list(MARKERS)), (prefix + "/muscles/names", list(CHANNELS))]


def test_flat_frame_types_are_only_i_and_f():
    markers, contractions = frame_values()
    layout = FlatLayout(MARKERS, CHANNELS, max_datagram=300)       # chunks too
    for datagram in layout.markers(1, 0.5, markers) + layout.muscles(1, 0.5, contractions):
        tags = datagram[datagram.index(b",") + 1:].split(b"\x00", 1)[0]
        assert set(tags.decode()) <= {"i", "f"}


def reassemble(datagrams, width):
    """{frame: values} from whole or chunk messages read by python-osc."""
    frames = {}
    for datagram in datagrams:
        message = OscMessage(datagram)
        p = message.params
        if message.address.endswith("/chunk"):
            number, _time, first, total, values = p[0], p[1], p[2], p[3], p[4:]
            buf = frames.setdefault(number, np.full(total * width, -1.0))
            buf[first * width:first * width + len(values)] = values
        else:
            frames[p[0]] = np.array(p[2:])
    return frames


@pytest.mark.parametrize("name", ["typed", "flat"])
@pytest.mark.parametrize("limit", [200, 300, 651, 652, 1472])
def test_chunks_keep_every_datagram_within_the_limit_and_reassemble(name, limit):
    markers, contractions = frame_values(1)
    layout = make_layout(name, MARKERS, CHANNELS, max_datagram=limit)
    grams = layout.markers(5, 2.0, markers)
    assert all(len(d) <= limit for d in grams)
    whole_size = 652 if name == "typed" else 648       # the module docstring's byte counts for K = 41
    assert (len(grams) == 1) == (limit >= whole_size)
    if len(grams) > 1:
        assert max(len(d) for d in grams) > limit - 4 * 3 - 8  # each chunk is as full as the limit allows
    np.testing.assert_array_equal(reassemble(grams, 3)[5], f32(markers).reshape(-1))
    grams = layout.muscles(5, 2.0, contractions)
    assert all(len(d) <= limit for d in grams)
    np.testing.assert_array_equal(reassemble(grams, 1)[5], f32(contractions))


@pytest.mark.parametrize("limit", [200, 600, 1472])
def test_channels_bundles_stay_within_the_limit_in_order(limit):
    markers, contractions = frame_values(2)
    layout = ChannelsLayout(MARKERS, CHANNELS, max_datagram=limit)
    grams = layout.markers(9, 3.0, markers)
    assert all(len(d) <= limit for d in grams)
    decoded = [messages_of(d) for d in grams]
    assert all(ms[0] == ("/streamer/frame", [9, 3.0]) for ms in decoded)   # every bundle says its frame
    order = [a.rsplit("/", 1)[1] for ms in decoded for a, _ in ms[1:]]
    assert order == list(MARKERS)
    assert len(ChannelsLayout(MARKERS, CHANNELS, max_datagram=limit).muscles(9, 3.0, contractions)) >= 1


def test_channels_names_with_reserved_characters_and_clashes():
    layout = ChannelsLayout(("left eye", "a#b"), ("jaw",))
    grams = layout.markers(1, 0.0, np.zeros((2, 3)))
    assert [a for a, _ in messages_of(grams[0])][1:] == ["/streamer/markers/left_eye", "/streamer/markers/a_b"]
    assert messages_of(layout.names()[0]) == [("/streamer/markers/names", ["left eye", "a#b"])]  # names as given
    with pytest.raises(UsageError, match="'a b' and 'a_b'"):
        ChannelsLayout(("a b", "a_b"), ())


@pytest.mark.parametrize("prefix", ["streamer", "/streamer/", "/a//b", "/a b", "/a/*", ""])
def test_bad_prefixes_are_refused(prefix):
    with pytest.raises(UsageError, match="prefix"):
        FlatLayout(MARKERS, CHANNELS, prefix=prefix)


def test_unknown_layout_and_wrong_sizes_are_clear_errors():
    with pytest.raises(UsageError, match="unknown OSC layout 'bundled'; known: typed, flat, channels"):
        make_layout("bundled", MARKERS, CHANNELS)
    for name in LAYOUTS:
        layout = make_layout(name, MARKERS, CHANNELS)
        with pytest.raises(UsageError, match="expected"):
            layout.markers(1, 0.0, np.zeros((40, 3)))
        with pytest.raises(UsageError, match="expected"):
            layout.muscles(1, 0.0, np.zeros(3))
        assert layout.muscles(1, 0.0, None) == []          # no rig attached: no muscle messages


def test_oscdump_reads_one_datagram_of_each_layout(oscdump):
    markers, contractions = frame_values(3)
    typed = TypedLayout(MARKERS, CHANNELS).markers(77, 1.25, markers)
    flat = FlatLayout(MARKERS, CHANNELS, prefix="/streamer/bo").muscles(77, 1.25, contractions)
    channels = ChannelsLayout(MARKERS, CHANNELS).markers(77, 1.25, markers)[:1]
    n_channel_messages = len(messages_of(channels[0]))
    lines = oscdump(typed + flat + channels, 2 + n_channel_messages)
    assert len(lines) == 2 + n_channel_messages
    by_address = {}
    for parts in lines:
        by_address.setdefault(parts[1], []).append(parts)
    (line,) = by_address["/streamer/markers"]
    assert line[2] == "id" + "f" * 123 and line[3] == "77" and float(line[4]) == 1.25
    # oscdump prints 6 decimals; NaN as "nan"
    np.testing.assert_allclose(np.array(line[5:], dtype=float), f32(markers).reshape(-1), atol=5e-7, rtol=1e-6)
    (line,) = by_address["/streamer/bo/muscles"]
    assert line[2] == "if" + "f" * len(CHANNELS) and line[3] == "77" and float(line[4]) == 1.25
    np.testing.assert_allclose(np.array(line[5:], dtype=float), f32(contractions), atol=5e-7, rtol=1e-6)
    (line,) = by_address["/streamer/frame"]
    assert line[2:] == ["if", "77", "1.250000"]
    for i, name in enumerate(MARKERS[:n_channel_messages - 1]):
        (line,) = by_address[f"/streamer/markers/{name}"]
        assert line[2] == "fff"
        np.testing.assert_allclose(np.array(line[3:], dtype=float), f32(markers[i]), atol=5e-7, rtol=1e-6)
    assert by_address["/streamer/markers/" + MARKERS[3]][0][3:] == ["nan", "nan", "nan"]


# ------------------------------------------------------------------------------------------------- rate cap


def admitted(cap, times):
    return [i for i, t in enumerate(times) if cap.admit(t)]


def test_a_cap_of_60_on_240_hz_sends_every_fourth_frame_steadily():
    times = np.arange(2400) / 240.0
    sent = admitted(RateCap(60), times)
    assert np.all(np.diff(sent) == 4) and sent[0] == 0
    assert len(sent) == 600


def test_a_cap_at_the_stream_rate_passes_every_frame_despite_jitter():
    rng = np.random.default_rng(0)
    times = np.arange(600) / 60.0 + rng.uniform(-0.003, 0.003, 600)
    assert admitted(RateCap(60), times) == list(range(600))


def test_a_cap_between_rates_keeps_the_average_rate():
    times = np.arange(1000) / 100.0           # 10 s at 100 Hz
    sent = admitted(RateCap(60), times)
    assert abs(len(sent) - 600) <= 1
    assert np.diff(sent).max() <= 2           # never a gap of more than one dropped frame


def test_the_cap_restarts_after_a_pause_and_when_time_runs_backwards():
    cap = RateCap(30)
    assert admitted(cap, [0.0, 0.01, 0.02, 0.034]) == [0, 3]
    assert cap.admit(5.0)                     # after a pause: at once
    assert not cap.admit(5.01)
    assert cap.admit(0.5)                     # a replay restarted: the grid starts again
    assert not cap.admit(0.51)
    assert cap.dropped == 4 and cap.admitted == 4


def test_no_cap_admits_everything_and_bad_caps_are_refused():
    cap = RateCap(None)
    assert all(cap.admit(t) for t in [0.0, 0.0, 0.0001])
    assert RateCap(0).admit(1.0)
    for bad in (-1, float("nan"), float("inf"), "60", True):
        with pytest.raises(UsageError, match="max_rate"):
            RateCap(bad)


@pytest.mark.parametrize("reserved", ["names", "chunk"])
def test_channels_layout_refuses_names_that_are_its_own_addresses(reserved):
    with pytest.raises(UsageError, match=f"{reserved!r} cannot be sent on the channels layout"):
        ChannelsLayout(("A", reserved), ())
    assert TypedLayout(("A", reserved), ()).markers(1, 0.0, np.zeros((2, 3)))   # the other layouts do not mind


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_frame_numbers_and_times_beyond_their_types_do_not_fail_the_frame(name):
    layout = make_layout(name, ("A",), ("jaw",))
    for number, time in ((2**31 + 5, 1e39), (-2**40, -1e300), (7, float("nan"))):
        for datagram in layout.markers(number, time, np.zeros((1, 3))) + layout.muscles(number, time, [0.0]):
            message = messages_of(datagram)[0]
            assert message[1][0] == ((number + 2**31) % 2**32) - 2**31      # wrapped into int32
            if name != "typed":
                assert np.isinf(message[1][1]) or np.isnan(message[1][1])    # float32: +-inf beyond its range


def test_each_encoded_frame_is_its_own_bytes_though_one_buffer_is_written_in_place():
    # The whole-message encoder writes every frame into one prebuilt buffer: what it returned for an earlier frame
    # must not change when the next is encoded (a sender may still hold it), and each must be the written-out layout.
    layout = TypedLayout(["a"])
    [first] = layout.markers(5, 0.25, np.array([[1.0, -2.0, np.nan]]))
    [second] = layout.markers(6, 0.5, [[3.0, 4.0, 5.0]])     # a list, as a caller may pass
    assert first == (b"/streamer/markers\x00\x00\x00,idfff\x00\x00\x00\x00\x00\x05"
                     b"\x3f\xd0\x00\x00\x00\x00\x00\x00\x3f\x80\x00\x00\xc0\x00\x00\x00\x7f\xc0\x00\x00")
    assert second == (b"/streamer/markers\x00\x00\x00,idfff\x00\x00\x00\x00\x00\x06"
                      b"\x3f\xe0\x00\x00\x00\x00\x00\x00\x40\x40\x00\x00\x40\x80\x00\x00\x40\xa0\x00\x00")
