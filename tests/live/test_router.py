"""Where the front of serve --workers sends each datagram and capture frame, and what it refuses (once, with the
session's reasons): literal datagrams, no sockets."""

import numpy as np
import pytest

from streamer.core.frames import CaptureFrame, SubjectMarkers
from streamer.formats.osc import encode_bundle, encode_message, parse_datagram
from streamer.live.router import Router, merge_status, split_performers

SENDER = ("127.0.0.1", 50000)


def router(**kwargs):
    # alice and carol on worker 0, bob on worker 1; worker 1 alone has the VMC output.
    return Router({"alice": 0, "bob": 1, "carol": 0}, {"Alice_Face": "alice", "bob": "bob", "carol": "carol"},
                  [{"osc 127.0.0.1:9001"}, {"osc 127.0.0.1:9001", "vmc 127.0.0.1:39539"}], **kwargs)


def frame(name):
    return encode_message(f"/mocap/{name}/frame", "idfff", [1, 0.5, 1.0, 2.0, 3.0])


def test_frames_and_marker_orders_go_unchanged_to_their_performers_worker():
    r = router()
    assert r.route(frame("bob"), SENDER) == [(1, frame("bob"))]
    assert r.route(frame("carol"), SENDER) == [(0, frame("carol"))]
    markers = encode_message("/mocap/alice/markers", "ss", ["Jaw", "Brow_L"])
    assert r.route(markers, SENDER) == [(0, markers)]
    assert not r.rejected and r.frames_in == 0  # the workers count what they take


def test_what_no_worker_takes_is_refused_here_with_the_sessions_reasons():
    r = router()
    assert r.route(frame("dave"), SENDER) == []
    assert r.route(encode_message("/mocap/frame", "idfff", [1, 0.5, 1.0, 2.0, 3.0]), SENDER) == []
    # A broken frame for a performer is that performer's worker's to refuse (and count as alice's), as today.
    assert r.route(b"/mocap/alice/frame\x00", SENDER) == [(0, b"/mocap/alice/frame\x00")]
    assert r.route(b"\x00\x01garbage", SENDER) == []
    assert r.route(frame("alice"), ("10.9.9.9", 4000)) == []
    assert dict(r.rejected) == {"unknown_address": 2, "malformed": 1, "forbidden_sender": 1}
    assert r.frames_in == 2  # two frames for nobody, counted in, as the session counts them


def test_controls_go_to_the_performers_worker_a_rate_for_everyone_to_every_worker():
    r = router()
    assert r.route(encode_message("/streamer/bob/rate", "f", [1.2]), SENDER) == \
        [(1, encode_message("/streamer/bob/rate", "f", [1.2]))]
    everyone = encode_message("/streamer/rate", "f", [1.3])
    assert r.route(everyone, SENDER) == [(0, everyone), (1, everyone)]
    vmc_off = encode_message("/streamer/output", "si", ["vmc 127.0.0.1:39539", 0])
    assert r.route(vmc_off, SENDER) == [(1, vmc_off)]
    osc_off = encode_message("/streamer/output", "si", ["osc 127.0.0.1:9001", 0])
    assert r.route(osc_off, SENDER) == [(0, osc_off), (1, osc_off)]
    assert not r.rejected


@pytest.mark.parametrize("message, reason", [
    (encode_message("/streamer/rate", "f", [9.0]), "bad_control"),           # refused once, not per worker
    (encode_message("/streamer/neutral", "i", [30]), "bad_control"),         # whose? (several performers)
    (encode_message("/streamer/dave/rate", "f", [1.0]), "bad_control"),
    (encode_message("/streamer/output", "si", ["osc 10.0.0.1:1", 1]), "bad_control"),
    (encode_message("/streamer/rate", "s", ["fast"]), "bad_types"),
    (encode_message("/elsewhere", "f", [1.0]), "unknown_address"),
])
def test_bad_controls_are_counted_once_in_the_front(message, reason):
    r = router()
    assert r.route(message, SENDER) == []
    assert dict(r.rejected) == {reason: 1}


def test_the_control_token_is_checked_in_the_front_and_forwarded_with_the_request():
    r = router(control_token="s3cret")
    assert r.route(encode_message("/streamer/bob/rate", "f", [1.2]), SENDER) == []
    with_token = encode_message("/streamer/bob/rate", "fs", [1.2, "s3cret"])
    assert r.route(with_token, SENDER) == [(1, with_token)]  # the worker checks it again
    assert dict(r.rejected) == {"bad_token": 1}


def test_a_bundle_is_split_into_each_workers_messages_in_order():
    r = router()
    bundle = encode_bundle([frame("alice"), frame("bob"), encode_message("/streamer/carol/rate", "f", [1.1]),
                            frame("dave")])
    routed = r.route(bundle, SENDER)
    assert [(w, parse_datagram(d)[0].address) for w, d in routed] == \
        [(0, "/mocap/alice/frame"), (1, "/mocap/bob/frame"), (0, "/streamer/carol/rate")]
    assert parse_datagram(routed[0][1])[0].args == parse_datagram(frame("alice"))[0].args
    assert dict(r.rejected) == {"unknown_address": 1}


def test_a_capture_frame_is_cut_by_subject_and_unbound_subjects_counted_once():
    r = router()
    markers = SubjectMarkers(("Jaw",), np.zeros((1, 3)))
    shares = r.split_capture(CaptureFrame(5, 0.1, {"Alice_Face": markers, "bob": markers, "carol": markers,
                                                   "Stranger": markers, "Other": markers}), "natnet 10.0.0.5")
    assert [(w, list(f.subjects), f.number, f.time) for w, f in shares] == \
        [(0, ["Alice_Face", "carol"], 5, 0.1), (1, ["bob"], 5, 0.1)]
    assert dict(r.rejected) == {"unknown_subject": 1} and r.frames_in == 1


def test_performers_are_dealt_to_workers_in_turn():
    assert split_performers(["a", "b", "c", "d", "e"], 2) == [["a", "c", "e"], ["b", "d"]]
    assert split_performers(["a", "b"], 4) == [["a"], ["b"]]


def test_status_sums_every_counter_and_keeps_the_daemons_order_of_performers():
    front = {"frames_in": 2, "rejected": {"unknown_address": 2}, "uptime_s": 3.0, "sources": {},
             "listening": {"osc_in": "127.0.0.1:9000"}, "performers": ["alice", "bob", "carol"],
             "workers": [{"index": 0, "state": "running"}, {"index": 1, "state": "restarting"}]}
    output = {"name": "osc 127.0.0.1:9001", "kind": "osc", "enabled": True, "sent": 10, "errors": 1,
              "encode_errors": 0, "failed": None}
    worker0 = {"frames_in": 20, "frames_out": 18, "clients": 1, "rejected": {"late": 2}, "output_errors": {},
               "dropped": {"ws#1": 0}, "outputs": [output], "performers": {"carol": {"frames_out": 9},
                                                                           "alice": {"frames_out": 9}}}
    worker1 = {**worker0, "rejected": {"late": 1, "burst": 4}, "performers": {"bob": {"frames_out": 18}},
               "outputs": [{**output, "sent": 5, "enabled": False}], "dropped": {"ws#1 b": 3}}
    status = merge_status(front, [worker0, worker1])
    assert status["frames_in"] == 42 and status["frames_out"] == 36 and status["clients"] == 2
    assert status["rejected"] == {"burst": 4, "late": 3, "unknown_address": 2}
    assert list(status["performers"]) == ["alice", "bob", "carol"]
    assert status["outputs"] == [{**output, "sent": 15, "errors": 2, "enabled": False}]
    assert status["dropped"] == {"ws#1": 0, "ws#1 b": 3}
    missing = merge_status(front, [worker0, None])
    assert [w["answered"] for w in missing["workers"]] == [True, False] and list(missing["performers"]) == \
        ["alice", "carol"]


def test_a_bundle_with_a_symbol_argument_keeps_every_message():
    """Review 2026-12-25: a bundle holding a good frame and a message with an `S` (symbol) argument raised in the
    front (the symbol could not be encoded again) and every frame in it was lost as an internal error."""
    from streamer.formats.osc import _pad_string, message_header

    r = router()
    symbol = message_header("/mocap/bob/markers", "S") + _pad_string("m1")
    routed = r.route(encode_bundle([frame("alice"), symbol, frame("carol")]), SENDER)
    assert [(w, parse_datagram(d)[0].address) for w, d in routed] == \
        [(0, "/mocap/alice/frame"), (1, "/mocap/bob/markers"), (0, "/mocap/carol/frame")]
    assert routed[1][1] == symbol      # forwarded as it came, for the worker's session to judge
    assert not r.rejected
