"""``streamer replay --as natnet|qtm --serve`` and ``streamer record --from natnet://|qtm://`` as processes: a real
AnimFace take recorded back through the live source path, one take per performer."""

import re
import subprocess

import numpy as np
import pytest

from streamer.formats.takes import read_take, write_take
from live_helpers import child_env, start_record, streamer_command



def start_replay(kind, takes, *extra):
    process = subprocess.Popen(streamer_command("replay", *takes, "--as", kind, "--serve", "127.0.0.1:0",
                                                "--wait-client", "--speed", "6", *extra),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
    line = process.stdout.readline()
    match = re.match(rf"serving {kind} 127\.0\.0\.1:(\d+)", line)
    assert match, (line, process.stderr.read() if process.poll() is not None else "")
    return process, int(match.group(1))


def record(url, out, *extra):
    return subprocess.run(streamer_command("record", "--from", url, "-o", out, "--idle", "1.5", *extra),
                          capture_output=True, text=True, env=child_env(), timeout=60)


@pytest.fixture(scope="module")
def takes(animface, tmp_path_factory):
    folder = tmp_path_factory.mktemp("takes")
    alice = read_take(animface / "JawMoCap.c3d").slice(0, 180)
    bob = read_take(animface / "CheeksMoCap.c3d").slice(0, 180)
    write_take(alice, folder / "Alice.npz")
    write_take(bob, folder / "Bob.npz")
    return {"Alice": alice, "Bob": bob, "paths": [folder / "Alice.npz", folder / "Bob.npz"]}


@pytest.mark.parametrize("kind", ["natnet", "qtm"])
def test_record_two_performers_from_a_replay(kind, takes, tmp_path):
    replay, port = start_replay(kind, takes["paths"])
    try:
        extra = ("--label-separator", "_") if kind == "qtm" else ()
        result = record(f"{kind}://127.0.0.1:{port}", f"{tmp_path}/{{subject}}.c3d", *extra)
        assert result.returncode == 0, result.stderr
        assert replay.wait(30) == 0
    finally:
        if replay.poll() is None:
            replay.kill()
        replay.wait()
    for name in ("Alice", "Bob"):
        recorded, original = read_take(tmp_path / f"{name}.c3d"), takes[name]
        assert recorded.markers == original.markers and recorded.n_frames == original.n_frames
        assert recorded.first_frame == original.first_frame
        np.testing.assert_allclose(recorded.frames, original.frames, atol=1e-3)


def test_record_one_file_takes_one_subject(takes, tmp_path):
    replay, port = start_replay("natnet", takes["paths"], "--natnet-version", "4.1")
    try:
        result = record(f"natnet://127.0.0.1:{port}", tmp_path / "rom.trc", "--subject", "Bob")
        assert result.returncode == 0, result.stderr
    finally:
        replay.wait(30)
    recorded = read_take(tmp_path / "rom.trc")
    np.testing.assert_allclose(recorded.frames, takes["Bob"].frames, atol=1e-3)


def test_replay_refuses_bad_combinations(takes):
    for args, words in [(("--as", "natnet"), "needs --serve"), (("--to", "127.0.0.1:9"), "plays one take")]:
        result = subprocess.run(streamer_command("replay", *takes["paths"], *args), capture_output=True, text=True,
                                env=child_env(), timeout=30)
        assert result.returncode == 2 and words in result.stderr, result.stderr
    result = subprocess.run(streamer_command("record", "--from", "natnet://127.0.0.1:9?group=1", "-o", "x.c3d"),
                            capture_output=True, text=True, env=child_env(), timeout=30)
    assert result.returncode == 2 and "unknown option" in result.stderr


def test_record_takes_exactly_the_frames_asked_and_checks_its_options_first(takes, tmp_path):
    """``--frames 60`` wrote 62 frames (those the source delivered before it stopped); ``--units parsecs`` was
    refused only after the whole session, its frames left in a spool; ``--frames -1`` recorded one frame."""
    replay, port = start_replay("natnet", takes["paths"][:1])
    try:
        result = record(f"natnet://127.0.0.1:{port}", tmp_path / "sixty.c3d", "--frames", "60")
        assert result.returncode == 0, result.stderr
    finally:
        replay.kill()
        replay.wait(30)
    assert read_take(tmp_path / "sixty.c3d").n_frames == 60
    for extra, says in ((("--units", "parsecs"), "unknown length unit"), (("--frames", "-1"), "--frames must be"),
                        (("--seconds", "0"), "--seconds must be")):
        result = subprocess.run(streamer_command("record", "--from", "127.0.0.1:0", "-o", str(tmp_path / "x.c3d"),
                                                 *extra), capture_output=True, text=True, env=child_env(), timeout=30)
        assert result.returncode == 2 and says in result.stderr, result.stderr
    result = subprocess.run(streamer_command("replay", str(takes["paths"][0]), "--to", "127.0.0.1:0"),
                            capture_output=True, text=True, env=child_env(), timeout=30)
    assert result.returncode == 2 and "port 0" in result.stderr
    result = subprocess.run(streamer_command("replay", *map(str, takes["paths"]), "--as", "natnet", "--serve",
                                             "127.0.0.1:65535"), capture_output=True, text=True, env=child_env(),
                            timeout=30)
    assert result.returncode == 2 and "Traceback" not in result.stderr and "65535" in result.stderr


def _send_performers(port, names, frames=5, markers=3):
    """What a daemon with these performers sends on one output: each performer's names and frames, performer by
    performer within each tick, each in datagrams of its own."""
    import socket
    import time

    from streamer.formats.osc_layouts import TypedLayout, performer_prefix

    layouts = {n: TypedLayout([f"m{i}" for i in range(markers)], prefix=performer_prefix(n)) for n in names}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for layout in layouts.values():
            for datagram in layout.names():
                sock.sendto(datagram, ("127.0.0.1", port))
        for number in range(frames):
            for k, layout in enumerate(layouts.values()):
                values = np.full((markers, 3), float(number + 10 * k))
                for datagram in layout.markers(number, number / 60, values):
                    sock.sendto(datagram, ("127.0.0.1", port))
            time.sleep(1 / 60)
    finally:
        sock.close()


def test_record_frames_from_several_performers_waits_for_each(tmp_path):
    """``--frames 1`` stopped at the first performer's first frame: the second performer, whose frame came in the
    next datagram, got no take."""
    process, port = start_record("-o", tmp_path / "{subject}.csv", "--frames", "1")
    try:
        _send_performers(port, ["alice", "bob"])
        assert process.wait(20) == 0, process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
    for k, name in enumerate(("alice", "bob")):
        take = read_take(tmp_path / f"{name}.csv")
        assert take.markers == ("m0", "m1", "m2") and take.n_frames == 1
        np.testing.assert_array_equal(take.frames[:, 0, 0], [10.0 * k])


def test_record_of_a_subject_that_never_comes_ends_with_an_error(tmp_path):
    """``--subject`` naming no performer of the stream (or any, from a daemon of one performer): the clocks never
    started and it waited for Ctrl-C, then exited 0."""
    for names, says in ((["alice"], "no frames of carol"), ([None], "one performer")):
        process, port = start_record("-o", tmp_path / "x.csv", "--subject", "carol", "--seconds", "0.5")
        try:
            _send_performers(port, names, frames=40)
            assert process.wait(20) == 2
            assert says in process.stderr.read()
        finally:
            if process.poll() is None:
                process.kill()
        assert not (tmp_path / "x.csv").exists()


def test_record_idle_stops_once_no_frame_is_recorded_though_a_full_performer_streams_on(tmp_path):
    """``record --frames 30 --idle 1`` from a daemon with two performers: a stops after 10 frames, b keeps
    streaming past its 30. Nothing more is recorded, so the recording stops a second later; b's frames, which go
    into no take, kept it waiting as long as b streamed."""
    import socket
    import time

    from streamer.formats.osc_layouts import TypedLayout, performer_prefix

    process, port = start_record("-o", tmp_path / "{subject}.c3d", "--frames", "30", "--idle", "1")
    layouts = {name: TypedLayout(("A", "B"), prefix=performer_prefix(name)) for name in ("a", "b")}
    started = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        for layout in layouts.values():
            for datagram in layout.names():
                sender.sendto(datagram, ("127.0.0.1", port))
        number = 0
        while process.poll() is None and time.monotonic() - started < 10:
            number += 1
            values = np.full((2, 3), float(number))
            for name, layout in layouts.items():
                if name == "b" or number <= 10:
                    for datagram in layout.markers(number, number / 60, values):
                        sender.sendto(datagram, ("127.0.0.1", port))
            time.sleep(0.02)
    stopped_after = time.monotonic() - started
    assert process.wait(10) == 0, process.stderr.read()
    process.stdout.close()
    process.stderr.close()
    assert stopped_after < 5, stopped_after               # b streamed for 10 s: it stopped on a's idle second
    assert read_take(tmp_path / "a.c3d").n_frames == 10
    assert read_take(tmp_path / "b.c3d").n_frames == 30
