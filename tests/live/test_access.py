"""Who may talk to the daemon: senders by network, pages by Host and Origin, the control token."""

import pytest

from streamer.errors import UsageError
from streamer.live.access import Role, SenderFilter, WebAccess, is_loopback, parse_networks, token_matches


def test_sender_filter_by_network():
    allowed = SenderFilter(parse_networks(["127.0.0.0/8", "::1", "10.2.0.0/16"]))
    assert allowed.allows("127.0.0.1") and allowed.allows("::1") and allowed.allows("10.2.200.3")
    assert allowed.allows("::ffff:10.2.0.9")             # IPv4 on a dual-stack socket
    assert not allowed.allows("10.3.0.1") and not allowed.allows("192.168.1.5") and not allowed.allows("junk")
    assert not SenderFilter(parse_networks(["127.0.0.0/8"])).allows("::1")


def test_bad_networks_are_usage_errors():
    with pytest.raises(UsageError, match="ADDRESS/BITS"):
        parse_networks(["10.0.0.0/99"])


def test_loopback():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.0.0.2") and not is_loopback("studio")


def test_token_matches():
    assert token_matches(None, None) and token_matches("x", None)
    assert token_matches("abc", "abc") and not token_matches("abd", "abc") and not token_matches(None, "abc")
    assert not token_matches(5, "abc")


def test_host_check_guards_against_dns_rebinding():
    web = WebAccess.for_bind("127.0.0.1")
    assert web.host_ok("127.0.0.1:8765") and web.host_ok("localhost:8765") and web.host_ok("[::1]:8765")
    assert not web.host_ok("evil.example:8765") and not web.host_ok(None)
    assert WebAccess.for_bind("0.0.0.0").host_ok("anything:1")
    named = WebAccess.for_bind("0.0.0.0", allowed_hosts=("studio.local",))
    assert named.host_ok("studio.local:8765") and not named.host_ok("evil.example")


def test_roles():
    web = WebAccess.for_bind("127.0.0.1", allowed_origins=("http://studio.example:3000",))
    assert web.role(None, "127.0.0.1:8765") is Role.READ                            # a tool
    assert web.role("http://127.0.0.1:8765", "127.0.0.1:8765") is Role.CONTROL      # the daemon's own page
    assert web.role("http://studio.example:3000", "127.0.0.1:8765") is Role.CONTROL
    assert web.role("http://evil.example", "127.0.0.1:8765") is Role.FOREIGN
    assert web.role("http://evil.example:8765", "evil.example:8765") is Role.FOREIGN  # rebinding: Host not ours


def test_roles_with_a_token():
    web = WebAccess.for_bind("0.0.0.0", token="t0k")
    page = "http://10.0.0.5:8765"
    assert web.role(page, "10.0.0.5:8765") is Role.READ                  # the page without the token watches
    assert web.role(page, "10.0.0.5:8765", token="t0k") is Role.CONTROL
    assert web.role(page, "10.0.0.5:8765", token="bad") is Role.READ
    assert web.role(None, "10.0.0.5:8765", token="t0k") is Role.CONTROL  # a tool that knows it
    assert web.role("http://evil.example", "10.0.0.5:8765", token="t0k") is Role.FOREIGN
