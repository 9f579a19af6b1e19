"""Output destinations as written on the command line or in the config (``HOST:PORT?key=value``)."""

from __future__ import annotations

import pytest

from streamer.errors import UsageError
from streamer.live.config import parse_destination


def test_vmc_names_option():
    assert parse_destination("127.0.0.1:39539", "vmc_out").names is None      # the daemon picks by the map
    assert parse_destination("127.0.0.1:39539?names=map", "vmc_out").names == "map"
    assert parse_destination("127.0.0.1:39539?names=vrm&max_rate=60", "vmc_out").names == "vrm"
    with pytest.raises(UsageError, match="names must be one of vrm, map"):
        parse_destination("127.0.0.1:39539?names=upper", "vmc_out")
    with pytest.raises(UsageError, match="unknown option 'names'"):
        parse_destination("127.0.0.1:9001?names=vrm", "osc_out")
