"""The live session fed literal datagrams: every bad input of the hostile-input issue, each with the exact bytes, and
the good frames around it untouched (equal to what a fresh pipeline makes of them)."""

import json
import logging
import math
import struct

import numpy as np
import pytest

from session_kit import OTHER, SENDER, SessionRig
from streamer.sources import Datagram
from streamer.formats.osc import encode_bundle, encode_message
from streamer.live import controls
from streamer.live.access import Role
from streamer.errors import ClientRefused


def assert_equal_to_reference(rig, numbers, **kw):
    reference = rig.reference(numbers, **kw)
    assert sorted(rig.out) == sorted(numbers)
    for n in numbers:
        np.testing.assert_allclose(rig.out[n][1], reference[n], atol=1e-4, err_msg=f"frame {n}")


def test_every_bad_input_is_counted_and_the_good_frames_are_untouched(caplog):
    rig = SessionRig(input_backlog=64)
    k = len(rig.calibration.markers)
    coords = list(rig.positions(0).reshape(-1))

    def frame_with(n, types, args):
        return encode_message("/mocap/frame", types, [n, n / 60, *args])

    bad = [
        (b"\x00garbage\xff", "malformed"),
        (rig.good(999_999)[:-7], "malformed"),                                       # truncated
        (encode_message("/mocap/frmae", "i", [21]), "unknown_address"),
        (encode_message("/foo", "", []), "unknown_address"),
        (frame_with(999_999, "id" + "f" * (3 * k - 1) + "s", coords[:-1] + ["x"]), "bad_types"),
        (encode_message("/mocap/frame", "sf" + "f" * 3 * k, ["1", 0.0] + coords), "bad_types"),
        (frame_with(999_999, "id" + "f" * (3 * k - 3), coords[:-3]), "bad_count"),  # one marker short
        (frame_with(999_999, "id" + "f" * (3 * k + 3), coords + [0, 0, 0]), "bad_count"),
        (encode_message("/mocap/frame", "id" + "f" * 3 * k, [999_999, math.nan] + coords), "non_finite"),
        (encode_message("/mocap/frame", "id" + "f" * 3 * k, [999_999, math.inf] + coords), "non_finite"),
        (frame_with(999_999, "id" + "f" * 3 * k, coords[:-1] + [math.inf]), "non_finite"),
        (encode_message("/mocap/markers", "ss", ["Some", "Other"]), "unknown_markers"),  # another face's markers
        (encode_message("/streamer/rate", "s", ["fast"]), "bad_types"),
        (encode_message("/streamer/rate", "f", [99.0]), "bad_control"),                 # out of range
        (encode_message("/streamer/rate/nowhere", "f", [1.2]), "bad_control"),          # no such region
        (encode_message("/streamer/neutral", "i", [0]), "bad_value"),
        (encode_message("/streamer/param/nothing", "f", [1.0]), "bad_control"),
        (encode_message("/streamer/output", "si", ["nowhere", 1]), "bad_control"),
        # more than 256 messages in one datagram: refused as a whole (had it applied, the rate would be 1.2)
        (encode_bundle([encode_message("/streamer/rate", "f", [1.2])] * 257), "too_many"),
    ]
    caplog.set_level(logging.INFO, logger="streamer.daemon")
    good = list(range(20))
    rig.feed_each(*(rig.good(n) for n in good))
    n = 20
    for datagram, _ in bad:  # each bad input between two good frames
        rig.feed_each(datagram, rig.good(n))
        good.append(n)
        n += 1
    missing = rig.positions(n).copy()
    missing[5] = np.nan   # a marker missing (NaN) is good input: processed with the marker left out
    missing_number = n
    rig.feed_each(rig.good(n, positions=missing))
    good.append(n)
    n += 1
    rig.feed_each(rig.good(n - 1), rig.good(n - 5))   # repeated, late
    rig.feed_each(rig.good(n))
    good.append(n)
    n += 1
    # a good frame in a bundle whose timetag lies in 2106: processed now, not withheld
    rig.feed_each(encode_bundle([rig.good(n)], timetag=0xFFFFFFFF00000000))
    good.append(n)
    n += 1
    # a burst: 200 frames in one read, three times the backlog: the newest 64 are processed
    burst = list(range(n, n + 200))
    rig.feed(*(rig.good(m) for m in burst))
    n += 200
    after = list(range(n, n + 20))
    rig.feed_each(*(rig.good(m) for m in after))
    expected_counts = {}
    for _, reason in bad:
        expected_counts[reason] = expected_counts.get(reason, 0) + 1
    expected_counts.update(repeated=1, late=1, burst=136)
    assert rig.rejected == expected_counts
    kept = burst[-64:]

    def positions_of(m):
        return missing if m == missing_number else rig.positions(m)

    assert_equal_to_reference(rig, good + kept + after, positions_of=positions_of)
    assert np.isnan(rig.out[missing_number][1][5]).all() and np.isfinite(rig.out[missing_number][1][6]).all()
    status = rig.session.status()
    assert status["state"]["rate"] == 1.5 and status["frames_out"] == len(good) + 64 + 20
    # each kind of fault logged once in the interval, not once per occurrence; a refused control once per distinct
    # refusal (the four here: a rate, a region, a parameter, an output), which a person typed and looks for
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    for kind in expected_counts:
        assert sum(w.startswith(kind + ":") for w in warnings) == (4 if kind == "bad_control" else 1), (kind,
                                                                                                        warnings)


def test_malformed_frames_in_a_bundle_do_not_count_toward_the_burst_limit():
    """Issue 11.1: after each good frame, a datagram holding 32 malformed /mocap/frame messages (a bundle: timetag 1,
    32 elements of 16 bytes, each just the address with no type tags) cost 297 of 300 good frames as `burst`."""
    rig = SessionRig()
    element = b"/mocap/frame\x00\x00\x00\x00"
    assert len(element) == 16
    junk = b"#bundle\x00" + struct.pack(">Q", 1) + (struct.pack(">i", 16) + element) * 32
    for n in range(300):
        rig.feed(rig.good(n), junk)   # one read batch each: the good frame and the junk behind it
    assert_equal_to_reference(rig, list(range(300)))
    assert "burst" not in rig.rejected and rig.rejected["bad_types"] == 300 * 32


def test_a_marker_declaration_applies_to_its_own_sender_only():
    """Issue 11.2: one `/mocap/markers ,s "ForeHead_M"` from anyone remapped the input of every sender."""
    rig = SessionRig()
    hostile = encode_message("/mocap/markers", "s", ["ForeHead_M"])
    rig.feed_each(*(rig.good(n) for n in range(10)))
    rig.feed(hostile, peer=OTHER)
    rig.feed_each(*(rig.good(n) for n in range(10, 30)))
    assert_equal_to_reference(rig, list(range(30)))
    assert rig.rejected == {}
    # a sender that re-declares its (calibration) order every second is not disturbed by ten hostile ones a second
    names = encode_message("/mocap/markers", "s" * len(rig.calibration.markers), list(rig.calibration.markers))
    for n in range(30, 90):
        if n % 60 == 0:
            rig.feed(names)
        if n % 6 == 0:
            rig.feed(hostile, peer=OTHER)
        rig.feed(rig.good(n), step_s=1 / 60)
    assert_equal_to_reference(rig, list(range(90)))
    # while the first sender streams, the other's frames are refused; once it has been silent for a second, the
    # other's frames are taken, decoded in its own declared order: one marker, the rest missing
    rig.feed(encode_message("/mocap/frame", "idfff", [90, 1.5, 1.0, 2.0, 3.0]), peer=OTHER)
    assert rig.rejected == {"other_sender": 1} and 90 not in rig.out
    rig.clock.advance(1.0)
    rig.feed(encode_message("/mocap/frame", "idfff", [90, 1.5, 1.0, 2.0, 3.0]), peer=OTHER)
    assert rig.session.status()["runs"] == 2   # each sender its own run
    seen = ~np.isnan(rig.out[90][1]).any(axis=1)
    assert seen.sum() == 1 and seen[rig.calibration.markers.index("ForeHead_M")]


def test_one_absurd_frame_number_costs_no_good_frame():
    """Issue 11.3: a valid /mocap/frame numbered 2^31-1 (all NaN) once a second made every later frame `late` for a
    second: 299 of 600 frames lost."""
    rig = SessionRig()
    absurd = rig.good(2**31 - 1, positions=np.full_like(rig.positions(0), np.nan))
    for n in range(600):
        if n % 60 == 30:
            rig.feed(absurd, step_s=0.0)
        rig.feed(rig.good(n), step_s=1 / 60)
    assert_equal_to_reference(rig, list(range(600)))
    assert rig.rejected == {"out_of_sequence": 10}
    # the same from another sender: refused while this one streams (as any frame of another sender would be)
    for n in range(600, 660):
        if n % 60 == 30:
            rig.feed(absurd, peer=OTHER, step_s=0.0)
        rig.feed(rig.good(n), step_s=1 / 60)
    assert_equal_to_reference(rig, list(range(660)))
    assert rig.rejected == {"out_of_sequence": 10, "other_sender": 1}


def test_a_sender_that_really_jumps_loses_one_frame_then_goes_on():
    rig = SessionRig()
    rig.feed_each(*(rig.good(n) for n in range(10)))
    rig.feed_each(*(rig.good(n) for n in range(50_000, 50_010)))
    assert sorted(rig.out) == list(range(10)) + list(range(50_001, 50_010))
    assert rig.rejected == {"out_of_sequence": 1} and rig.session.status()["runs"] == 2


def test_a_pause_then_a_restart_from_zero_is_a_new_run(caplog):
    rig = SessionRig()
    caplog.set_level(logging.INFO, logger="streamer.daemon")
    rig.feed_each(*(rig.good(n) for n in range(100, 110)))
    rig.feed_each(rig.good(50))               # falls back at once: late, dropped
    rig.clock.advance(1.1)                    # the sender pauses, then starts again from 0
    rig.feed_each(*(rig.good(n, positions=rig.positions(20 + n)) for n in range(10)))
    assert sorted(rig.out) == list(range(10)) + list(range(100, 110))
    status = rig.session.status()
    assert status["runs"] == 2 and status["rejected"] == {"late": 1} and status["last_frame"] == 9
    assert any("new run: jaw frame 0 after 109" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("hostile", ["absurd_time", "clock_jump"])
def test_time_stamps_cannot_corrupt_the_running_statistics(hostile):
    """Issue 11.5: one frame with time 1e300 collapsed the running weight statistics (3.6 mm off a clean run for 10
    s); a sender's clock that jumps forward did the same."""
    frames = list(range(600))
    clean = SessionRig(stats="running")
    clean.feed_each(*(clean.good(n) for n in frames))
    rig = SessionRig(stats="running")
    for n in frames:
        t = n / 60
        if hostile == "absurd_time" and n == 100:
            rig.feed(rig.good(n, time_s=1e300), step_s=0.0)   # refused as bad_time, then the real frame 100
        if hostile == "clock_jump" and n >= 100:
            t += 10_000.0                                     # the clock leaps and stays leapt
        rig.feed(rig.good(n, time_s=t), step_s=1 / 60)
    worst = 0.0
    for n in frames:
        if n in rig.out:
            worst = max(worst, float(np.nanmax(np.abs(rig.out[n][1] - clean.out[n][1]))))
    if hostile == "absurd_time":
        assert rig.rejected == {"bad_time": 1} and sorted(rig.out) == frames
        assert worst < 1e-4   # identical to the clean run
    else:
        assert rig.rejected == {"out_of_sequence": 1} and sorted(rig.out) == [n for n in frames if n != 100]
        assert worst < 0.05, worst  # one frame missing from the statistics, nothing more (the bug: 3.6 mm)
        assert rig.out[300][0] == pytest.approx(300 / 60 + 10_000.0)   # outputs keep the sender's own time


def test_datagrams_from_outside_allow_from_are_refused():
    rig = SessionRig(allow_from=("10.1.0.0/16",))
    rig.feed_each(rig.good(0), peer=("127.0.0.1", 5000))
    rig.feed_each(rig.good(1), peer=("10.1.2.3", 5000))
    rig.clock.advance(1.0)  # (another sender of the same performer is taken after a pause)
    rig.feed_each(rig.good(2), peer=("::ffff:10.1.2.4", 5000, 0, 0))
    assert sorted(rig.out) == [1, 2] and rig.rejected == {"forbidden_sender": 1}


def test_control_needs_the_token_when_one_is_set():
    rig = SessionRig(control_token="s3cret")
    rig.feed(encode_message("/streamer/rate", "f", [1.2]))
    rig.feed(encode_message("/streamer/rate", "fs", [1.3, "wrong"]))
    assert rig.pipeline.rate == 1.5 and rig.rejected == {"bad_token": 2}
    rig.feed(encode_message("/streamer/rate", "fs", [1.2, "s3cret"]))
    rig.feed(encode_message("/streamer/output", "sis", ["osc 127.0.0.1:9", 0, "s3cret"]))
    assert rig.pipeline.rate == pytest.approx(1.2) and rig.output.enabled is False
    rig.feed(rig.good(0))
    assert rig.out == {}  # the output is off


def test_controls_apply_from_the_next_frame_in_batch_order():
    rig = SessionRig()
    from streamer.core.frames import MarkerFrame
    from streamer.core.pipeline import Pipeline

    rig.feed(rig.good(0), encode_message("/streamer/rate", "f", [1.0]), rig.good(1))
    reference = Pipeline(rig.calibration, rate=1.5, stats="frozen")
    first = reference.push(MarkerFrame(0, 0.0, rig.positions(0))).exaggerated
    reference.set_rate(1.0)
    second = reference.push(MarkerFrame(1, 1 / 60, rig.positions(1))).exaggerated
    np.testing.assert_allclose(rig.out[0][1], first, atol=1e-4)
    np.testing.assert_allclose(rig.out[1][1], second, atol=1e-4)
    assert np.abs(first - second).max() > 0.1  # the change made a difference


def test_websocket_clients_get_hello_basis_frames_and_controls():
    rig = SessionRig()
    client = rig.session.open_client("ws#1", Role.CONTROL)
    lane, hello = client.next_message()
    hello = json.loads(hello)
    assert lane == "control" and hello["type"] == "hello" and hello["performer"] == "jaw"
    assert hello["performers"] == ["jaw"] and hello["control"] is True
    rig.feed(rig.good(0))
    lane, frame = client.next_message()
    frame = json.loads(frame)
    assert lane == "frame" and frame["n"] == 0 and frame["performer"] == "jaw" and "end_to_end_ms" in frame
    rig.session.client_text(client, json.dumps({"type": "set_rate", "value": 1.1}))
    messages = [json.loads(client.next_message()[1]) for _ in range(2)]
    assert [m["type"] for m in messages] == ["state", "ack"] and messages[0]["state"]["rate"] == 1.1
    assert messages[1]["request"] == {"type": "set_rate", "value": 1.1}
    # 2,000 nested arrays from the page's own origin (issue 11.6): an error answer, not a RecursionError
    rig.session.client_text(client, "[" * 2000 + "]" * 2000)
    error = json.loads(client.next_message()[1])
    assert error["type"] == "error" and error["reason"] == "malformed"
    reader = rig.session.open_client("ws#2", Role.READ)
    reader.next_message()
    rig.session.client_text(reader, json.dumps({"type": "set_rate", "value": 1.0}))
    assert json.loads(reader.next_message()[1])["reason"] == "forbidden" and rig.pipeline.rate == 1.1


def test_the_client_limit_is_kept():
    rig = SessionRig(max_clients=2)
    rig.session.open_client("a", Role.READ)
    second = rig.session.open_client("b", Role.READ)
    with pytest.raises(ClientRefused) as refused:
        rig.session.open_client("c", Role.READ)
    assert refused.value.status == 503 and rig.rejected == {"too_many_clients": 1}
    rig.session.close_client(second)
    rig.session.open_client("d", Role.READ)


def test_an_output_that_fails_is_counted_and_the_others_go_on():
    rig = SessionRig()
    rig.feed(rig.good(0))
    rig.session.output_failed(rig.output, "send", ConnectionRefusedError(111, "Connection refused"))
    rig.feed(rig.good(1))
    status = rig.session.status()
    assert status["output_errors"] == {"osc 127.0.0.1:9": 1} and sorted(rig.out) == [0, 1]
    assert rig.session.control(controls.SetOutput("osc 127.0.0.1:9", True), "test") is None


def two_performers(**session_args):
    from live_helpers import live_files
    from streamer.core.pipeline import Pipeline
    from streamer.live.outputs import OscOutput
    from streamer.live.session import LiveSession, PerformerSetup

    calibration = live_files()["calibration_obj"]
    setups = [PerformerSetup("alice", Pipeline(calibration, rate=1.5, stats="frozen"), subject="Alice"),
              PerformerSetup("bob", Pipeline(calibration, rate=1.0, stats="frozen"), subject="Bob")]
    output = OscOutput("osc 127.0.0.1:9", ("127.0.0.1", 9), setups, several=True)
    return calibration, LiveSession(setups, [output], **session_args)


def test_two_performers_over_osc_each_equal_to_its_own_pipeline():
    from pythonosc.osc_message import OscMessage as PyOscMessage

    from live_helpers import live_files
    from streamer.sources import Datagram

    calibration, session = two_performers()
    data = live_files()["excerpt"].reorder(calibration.markers).frames
    k = len(calibration.markers)
    out = {"alice": {}, "bob": {}}
    for n in range(40):
        batch = []
        for name, shift in (("alice", 0), ("bob", 50)):
            values = [float(v) for v in data[n + shift].reshape(-1)]
            batch.append(Datagram(encode_message(f"/mocap/{name}/frame", "id" + "f" * 3 * k, [n, n / 60, *values]),
                                  SENDER, n * 16_666_667))
        for send in session.receive_datagrams(batch):
            message = PyOscMessage(send.payload)
            performer = message.address.split("/")[2]
            assert message.address == f"/streamer/{performer}/markers"
            out[performer][message.params[0]] = np.array(message.params[2:]).reshape(-1, 3)
    # a frame for nobody, and a control for one performer
    list(session.receive_datagrams([Datagram(encode_message("/mocap/carol/frame", "i", [1]), SENDER, 0)]))
    list(session.receive_datagrams([Datagram(encode_message("/mocap/frame", "i", [1]), SENDER, 0)]))
    assert session.control(controls.SetRegionRate("mouth", 1.2), "test") is not None   # whose? refused
    assert session.control(controls.SetRate(1.1, "bob"), "test") is None
    assert session.performers["bob"].pipeline.rate == 1.1 and session.performers["alice"].pipeline.rate == 1.5
    from streamer.core.frames import MarkerFrame
    from streamer.core.pipeline import Pipeline

    for name, shift, rate in (("alice", 0, 1.5), ("bob", 50, 1.0)):
        reference = Pipeline(calibration, rate=rate, stats="frozen")
        assert sorted(out[name]) == list(range(40))
        for n in range(40):
            expected = reference.push(MarkerFrame(n, n / 60, data[n + shift])).exaggerated.astype(np.float32)
            np.testing.assert_allclose(out[name][n], expected, atol=1e-4, err_msg=f"{name} frame {n}")
    status = session.status()
    assert set(status["performers"]) == {"alice", "bob"} and status["frames_out"] == 80
    assert status["rejected"]["unknown_address"] == 2 and status["rejected"]["bad_control"] == 1


def test_capture_frames_map_by_name_per_subject():
    from live_helpers import live_files
    from streamer.core.frames import CaptureFrame, MarkerFrame, SubjectMarkers
    from streamer.core.pipeline import Pipeline

    calibration, session = two_performers()
    data = live_files()["excerpt"].reorder(calibration.markers).frames
    names = list(calibration.markers)
    # Alice's stream names its markers in reverse order, in metres, and adds one the calibration does not know;
    # Bob's lacks one marker. A third subject is nobody's.
    order = names[::-1] + ["Extra"]
    sends = []
    for n in range(30):
        alice = np.vstack([data[n][::-1] / 1000.0, [[0.0, 0.0, 0.0]]])
        bob = np.delete(data[n + 50], 3, axis=0)
        frame = CaptureFrame(1000 + n, 10.0 + n / 60, {
            "Alice": SubjectMarkers(tuple(order), alice),
            "Bob": SubjectMarkers(tuple(names[:3] + names[4:]), bob),
            "Carol": SubjectMarkers(("x", "y", "z"), np.zeros((3, 3)))})
        sends += list(session.receive_capture(frame, int((100 + n / 60) * 1e9), "natnet test",
                                              convert=lambda p: p * 1000.0))
    status = session.status()
    assert status["rejected"] == {"unknown_subject": 30}
    alice_map, bob_map = status["performers"]["alice"]["mapping"], status["performers"]["bob"]["mapping"]
    assert alice_map["mapped"] == len(names) and alice_map["ignored"] == ["Extra"] and alice_map["missing"] == []
    assert bob_map["missing"] == [names[3]]
    assert status["performers"]["alice"]["frames_out"] == 30 == status["performers"]["bob"]["frames_out"]
    reference = Pipeline(calibration, rate=1.5, stats="frozen")
    from pythonosc.osc_message import OscMessage as PyOscMessage

    got = {}
    for send in sends:
        message = PyOscMessage(send.payload)
        if message.address == "/streamer/alice/markers":
            got[message.params[0]] = np.array(message.params[2:]).reshape(-1, 3)
    for n in range(30):
        expected = reference.push(MarkerFrame(1000 + n, 10.0 + n / 60, data[n])).exaggerated.astype(np.float32)
        np.testing.assert_allclose(got[1000 + n], expected, atol=2e-3)


def test_a_single_performer_binds_to_the_first_subject_that_fits():
    from streamer.core.frames import CaptureFrame, SubjectMarkers

    rig = SessionRig()
    names = tuple(rig.calibration.markers)
    frame = CaptureFrame(1, 0.0, {"Prop": SubjectMarkers(("a", "b"), np.zeros((2, 3))),
                                  "Face": SubjectMarkers(names, rig.positions(0))})
    rig.collect(rig.session.receive_capture(frame, rig.clock.ns, "qtm test"))
    assert sorted(rig.out) == [1] and rig.session.performers["jaw"].subject == "Face"
    assert rig.rejected == {"unknown_subject": 1}


def test_one_performers_bad_frames_never_stop_the_other():
    from pythonosc.osc_message import OscMessage as PyOscMessage

    from live_helpers import live_files
    from streamer.sources import Datagram

    calibration, session = two_performers()
    data = live_files()["excerpt"].reorder(calibration.markers).frames
    k = len(calibration.markers)
    bob = []
    for n in range(30):
        values = [float(v) for v in data[n].reshape(-1)]
        batch = [Datagram(encode_message("/mocap/alice/frame", "id" + "f" * (3 * k - 3), [n, n / 60, *values[:-3]]),
                          SENDER, n * 16_666_667),                                     # a marker short: refused
                 Datagram(encode_message("/mocap/alice/frame", "id" + "f" * 3 * k, [n, math.inf, *values]),
                          SENDER, n * 16_666_667),                                     # an infinite time: refused
                 Datagram(encode_message("/mocap/bob/frame", "id" + "f" * 3 * k, [n, n / 60, *values]),
                          OTHER, n * 16_666_667)]
        for send in session.receive_datagrams(batch):
            message = PyOscMessage(send.payload)
            assert message.address.startswith("/streamer/bob/")
            if message.address == "/streamer/bob/markers":
                bob.append(message.params[0])
    status = session.status()
    assert bob == list(range(30)) and status["performers"]["alice"]["frames_out"] == 0
    assert status["performers"]["alice"]["rejected"] == {"bad_count": 30, "non_finite": 30}
    assert status["performers"]["bob"]["rejected"] == {}


def test_a_flood_of_new_senders_never_forgets_the_streaming_one():
    rig = SessionRig()
    names = list(rig.calibration.markers)
    order = names[::-1]                                   # the sender streams in an order of its own
    rig.feed(encode_message("/mocap/markers", "s" * len(order), order))
    k = len(names)

    def reversed_frame(n):
        values = [float(v) for v in rig.positions(n)[::-1].reshape(-1)]
        return encode_message("/mocap/frame", "id" + "f" * 3 * k, [n, n / 60, *values])

    for n in range(10):
        rig.feed(reversed_frame(n), step_s=1 / 60)
        for port in range(100):                            # 100 new "senders" between two frames
            rig.feed(encode_message("/mocap/markers", "s", ["ForeHead_M"]), peer=("127.0.0.1", 20000 + 100 * n + port),
                     step_s=0.0)
    assert_equal_to_reference(rig, list(range(10)))
    assert len(rig.session.performers["jaw"].senders) <= 64


def test_another_senders_flood_never_trims_the_streams_own_frames():
    rig = SessionRig()
    rig.feed(rig.good(0))
    for n in range(1, 20):
        # the stream's frame and a hundred frames of another sender in one read
        batch = [Datagram(rig.good(n), SENDER, rig.clock.ns)]
        batch += [Datagram(rig.good(10_000 + m), OTHER, rig.clock.ns) for m in range(100)]
        rig.clock.advance(1 / 60)
        rig.collect(rig.session.receive_datagrams(batch))
    assert_equal_to_reference(rig, list(range(20)))
    assert rig.rejected == {"burst": 19 * 68, "other_sender": 19 * 32}


def test_every_performers_markers_of_a_batch_go_out_before_their_solves_and_the_results_are_unchanged():
    """A capture tick's performers arrive in one batch: the last one's markers must not wait for the others' muscle
    solves. A performer's second frame in the batch first finishes the deferred ones, so each pipeline gets the
    calls it would get one frame at a time: markers and contractions equal a frame-by-frame reference."""
    from pythonosc.osc_message import OscMessage as PyOscMessage

    from live_helpers import live_files
    from streamer.core.frames import MarkerFrame
    from streamer.core.pipeline import Pipeline
    from streamer.daemon import build_solver
    from streamer.live.outputs import OscOutput
    from streamer.live.session import LiveSession, PerformerSetup
    from streamer.sources import Datagram

    calibration = live_files()["calibration_obj"]
    data = live_files()["excerpt"].reorder(calibration.markers).frames
    k = len(calibration.markers)

    def pipeline():
        return Pipeline(calibration, rate=1.5, stats="frozen", solver=build_solver("streamer-face", calibration)[0])

    setups = [PerformerSetup(name, pipeline()) for name in ("alice", "bob", "carol")]
    session = LiveSession(setups, [OscOutput("osc 127.0.0.1:9", ("127.0.0.1", 9), setups, several=True)])
    shifts = {"alice": 0, "bob": 40, "carol": 80}

    def datagram(name, n):
        values = [float(v) for v in data[n + shifts[name]].reshape(-1)]
        return Datagram(encode_message(f"/mocap/{name}/frame", "id" + "f" * 3 * k, [n, n / 60, *values]), SENDER,
                        n * 16_666_667)

    order, got = [], {}
    # One tick of all three, then alice's next frame in the same batch (a burst), bob's, and carol's alone.
    batches = [[datagram("alice", 0), datagram("bob", 0), datagram("carol", 0), datagram("alice", 1),
                datagram("bob", 1)], [datagram("carol", 1)]]
    for batch in batches:
        for send in session.receive_datagrams(batch):
            message = PyOscMessage(send.payload)
            _, _, name, kind = message.address.split("/")
            if kind in ("markers", "muscles"):
                order.append((name, kind, message.params[0]))
                got[name, kind, message.params[0]] = np.array(message.params[2:])
    assert order == [("alice", "markers", 0), ("bob", "markers", 0), ("carol", "markers", 0),
                     ("alice", "muscles", 0), ("bob", "muscles", 0), ("carol", "muscles", 0),
                     ("alice", "markers", 1), ("bob", "markers", 1), ("alice", "muscles", 1), ("bob", "muscles", 1),
                     ("carol", "markers", 1), ("carol", "muscles", 1)]
    for name, shift in shifts.items():
        reference = pipeline()
        for n in (0, 1):
            expected = reference.push(MarkerFrame(n, n / 60, data[n + shift]))
            np.testing.assert_allclose(got[name, "markers", n], expected.exaggerated.astype(np.float32).reshape(-1),
                                       atol=1e-4, err_msg=f"{name} frame {n}")
            np.testing.assert_allclose(got[name, "muscles", n], expected.contractions.astype(np.float32), atol=1e-6,
                                       err_msg=f"{name} frame {n} contractions")
    assert all(p.processing.summary()["count"] == 2 for p in session.performers.values())


def test_a_frame_number_that_wraps_past_int32_goes_on_counting():
    """Review 2026-12-25: after 2^31 - 1 the next int32 is -2^31; every frame after the wrap was refused as late
    until the sender had been refused for a second (60 frames lost at 60 Hz)."""
    rig = SessionRig()
    numbers = [2**31 - 120 + i for i in range(120)] + [-(2**31) + i for i in range(120)]
    for i, n in enumerate(numbers):
        rig.feed(rig.good(n, time_s=i / 60, positions=rig.positions(i)), step_s=1 / 60)
    assert sorted(rig.out) == sorted(numbers)
    assert rig.rejected == {} and rig.session.status()["runs"] == 1
    reference = rig.reference(range(240), times=lambda i: i / 60)
    for i, n in enumerate(numbers):
        np.testing.assert_array_equal(rig.out[n][1].reshape(-1, 3), reference[i])


@pytest.mark.parametrize("value", [1e20, -3e38, 1e7])
def test_one_frame_with_an_absurd_coordinate_is_refused_and_bends_nothing_after(value):
    """Review 2026-12-25: one in-sequence frame with a coordinate of 1e20 (finite, so not refused as Inf) entered
    the slew limit's memory and left the output 800 mm off for more than 30 s of good frames. A coordinate beyond
    1 km of the origin (this calibration is in mm) is no marker's: the frame is refused (``bad_value``, as an Inf
    is refused), counted, and the good frames after it are what a pipeline that never saw it makes of them."""
    rig = SessionRig()
    bad = rig.positions(10).copy()
    bad[0, 1] = value
    frames = [rig.good(n) for n in range(10)] + [rig.good(10, positions=bad)] + [rig.good(n) for n in range(11, 600)]
    rig.feed_each(*frames)
    assert rig.rejected == {"bad_value": 1}
    assert sorted(rig.out) == [n for n in range(600) if n != 10]
    reference = rig.reference([n for n in range(600) if n != 10])
    for n, expected in reference.items():
        np.testing.assert_array_equal(rig.out[n][1].reshape(-1, 3), expected)


def test_a_neutral_capture_never_takes_an_absurd_frame():
    rig = SessionRig()
    rig.feed_each(*(rig.good(n) for n in range(10)))
    rig.pipeline.capture_neutral(3)
    bad = rig.positions(10).copy()
    bad[5] = 1e30
    rig.feed_each(rig.good(10), rig.good(11, positions=bad), rig.good(12), rig.good(13))
    assert rig.rejected == {"bad_value": 1}
    assert np.isfinite(rig.pipeline.neutral).all() and np.abs(rig.pipeline.neutral).max() < 1e4


@pytest.mark.parametrize("restart_at", [0.0, 1100.0, 1e8])
def test_a_sender_that_comes_back_from_another_port_is_re_based_as_the_same_one(restart_at):
    """Review 2026-12-25: the pipeline-time re-basing was kept per sender, the pipeline per performer: a sender
    restarting on a new source port (a new sender to the session) with its clock elsewhere handed the pipeline
    the whole leap, and the running statistics collapsed (3.5 mm off the same restart from the same port)."""
    def run(second_peer):
        rig = SessionRig(stats="running")
        rig.feed_each(*(rig.good(n, time_s=1000 + n / 60) for n in range(200)), peer=SENDER)
        rig.clock.advance(1.5)  # silence: the sender restarts
        rig.feed_each(*(rig.good(n, time_s=restart_at + (n - 200) / 60) for n in range(200, 400)), peer=second_peer)
        return rig

    same, other = run(SENDER), run(OTHER)
    assert same.rejected == other.rejected == {}
    for n in range(400):
        np.testing.assert_array_equal(other.out[n][1], same.out[n][1])
