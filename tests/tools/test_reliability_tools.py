"""Short runs of the reliability tools (their long runs' figures are in docs/reliability.md), so every change runs
them: a fuzz of a few thousand datagrams, a soak of a few seconds, a crowd of WebSocket clients. Each tool checks
every good frame against the offline result itself and exits non-zero on a loss, a change or a crash."""

import subprocess
import sys
from pathlib import Path

from live_helpers import child_env

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def run_tool(name, *args, timeout=600):
    result = subprocess.run([sys.executable, str(TOOLS / name), *args], capture_output=True, text=True,
                            env=child_env(), timeout=timeout, cwd=TOOLS.parent)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout


def test_fuzz_loses_and_changes_no_good_frame():
    out = run_tool("fuzz_daemon.py", "--datagrams", "4000", "--per-frame", "40")
    assert "| good frames lost | 0 |" in out and "| good frames changed (> 1e-4 from offline) | 0 " in out
    assert "| internal errors (tracebacks) | 0 |" in out and "| daemon alive at the end | yes" in out


def test_soak_of_a_few_seconds_loses_nothing():
    out = run_tool("soak.py", "--minutes", "0.1", "--every", "2", "--rate", "120", "--readers", "2")
    assert ", lost 0," in out


def test_a_crowd_of_clients_costs_the_osc_stream_nothing():
    out = run_tool("clients.py", "--clients", "40", "--rounds", "1", "--seconds", "2", "--rate", "120",
                   "--max-clients", "24", "--rig", "none")
    assert "lost" in out and ", 0 lost;" in out
