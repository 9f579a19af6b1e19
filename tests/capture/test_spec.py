"""The --input URL."""

import pytest

from streamer.capture.spec import InputSpec, parse_input
from streamer.errors import UsageError


@pytest.mark.parametrize("text, expected", [
    ("osc://127.0.0.1:9000", InputSpec("osc", "127.0.0.1", 9000)),
    ("natnet://10.0.0.5", InputSpec("natnet", "10.0.0.5", 1510, 1511)),
    ("natnet://10.0.0.5:4000", InputSpec("natnet", "10.0.0.5", 4000, 4001)),
    ("natnet://10.0.0.5?multicast=239.255.42.99&interface=10.0.0.2",
     InputSpec("natnet", "10.0.0.5", 1510, 1511, "239.255.42.99", "10.0.0.2")),
    ("natnet://10.0.0.5?multicast", InputSpec("natnet", "10.0.0.5", 1510, 1511, "239.255.42.99")),
    ("natnet://10.0.0.5:1510?data_port=2000", InputSpec("natnet", "10.0.0.5", 1510, 2000)),
    ("qtm://192.168.1.9", InputSpec("qtm", "192.168.1.9", 22223)),
    ("QTM://[::1]:22224", InputSpec("qtm", "::1", 22224)),
])
def test_parse(text, expected):
    spec = parse_input(text)
    assert spec == expected
    assert parse_input(spec.url) == spec


@pytest.mark.parametrize("text, words", [
    ("127.0.0.1:9000", "expected osc://"), ("udp://h:1", "expected osc://"), ("osc://h", "a port is needed"),
    ("natnet://h:99999", "port"), ("natnet://h?multicast=10.0.0.1", "not a multicast group"),
    ("natnet://h?interface=eth0", "not an IP address"), ("natnet://h?group=239.1.1.1", "unknown option"),
    ("qtm://h?multicast=239.1.1.1", "unknown option"), ("natnet://h/path", "unexpected path"),
    ("natnet://h?multicast=239.0.0.1&multicast=239.0.0.2", "given twice"), ("natnet://h?data_port=x", "number"),
])
def test_refused(text, words):
    with pytest.raises(UsageError, match=words):
        parse_input(text)
