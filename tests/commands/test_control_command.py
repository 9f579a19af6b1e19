"""`streamer control` (python-osc on the sending side) against a running daemon."""

import subprocess

import pytest

from live_helpers import ThreadDaemon, child_env, live_files, streamer_command, wait_for
from streamer.daemon import DaemonConfig


def control(*args):
    return subprocess.run(streamer_command("control", *args), capture_output=True, text=True, env=child_env(),
                          timeout=60)


def test_control_sets_rates_and_starts_a_neutral_capture():
    files = live_files()
    daemon = ThreadDaemon(DaemonConfig(calibration=files["calibration"], rig="none", osc_in="127.0.0.1:0",
                                       ws="127.0.0.1:0", status_interval=60.0))
    address = "%s:%d" % daemon.osc_in
    try:
        result = control(address, "--rate", "1.25", "--region-rate", "mouth=1.6", "--neutral", "30")
        assert result.returncode == 0, result.stderr
        assert result.stdout.splitlines() == ["sent /streamer/rate 1.25", "sent /streamer/rate/mouth 1.6",
                                              "sent /streamer/neutral 30"]
        state = wait_for(lambda: (s := daemon.status()["state"])["capturing_neutral"] and s, 10,
                         what="the requests to apply")
        assert state["rate"] == 1.25 and state["region_rates"] == {"mouth": 1.6}   # not float32's 1.600000023841858
        assert "OSC has no reply" in result.stderr      # "sent" is all it can tell
        result = control(address, "--clear-region-rate", "mouth")
        assert result.returncode == 0 and result.stdout.splitlines() == ["sent /streamer/rate/mouth"], result.stderr
        wait_for(lambda: daemon.status()["state"]["region_rates"] == {}, 10, what="mouth to follow the rate again")
        result = control(address, "--rate", "9")   # out of range: refused here, as the daemon would refuse it
        assert result.returncode == 2 and "rate must be between" in result.stderr and not result.stdout
        from pythonosc.udp_client import SimpleUDPClient
        SimpleUDPClient(*daemon.osc_in).send_message("/streamer/rate", 9.0)    # sent anyway: the daemon refuses it
        wait_for(lambda: daemon.status()["rejected"].get("bad_control") == 1, 10, what="the refusal")
        control(address, "--clear-region-rate", "mouht")                           # a typo: refused by the daemon
        wait_for(lambda: daemon.status()["rejected"].get("bad_control") == 2, 10, what="the second refusal")
    finally:
        daemon.stop()


def test_control_needs_something_to_send():
    result = control("127.0.0.1:9")
    assert result.returncode == 2 and "nothing to send" in result.stderr
    for args, says in ((("no.such.invalid:9000", "--rate", "1.2"), "no.such.invalid"),   # a traceback before
                       (("127.0.0.1:0", "--rate", "1.2"), "port 0"),
                       (("127.0.0.1:9", "--rate", "nan"), "rate must be"),
                       (("127.0.0.1:9", "--region-rate", "mouth=7"), "mouth")):
        result = control(*args)
        assert result.returncode == 2 and says in result.stderr and "Traceback" not in result.stderr, result.stderr
    result = control("127.0.0.1:9", "--output", "osc x=maybe")
    assert result.returncode == 2 and "NAME=on" in result.stderr
