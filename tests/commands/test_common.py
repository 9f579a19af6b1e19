"""What every command shares (streamer/cli.py, streamer/commands/_common.py, the atomic writes): a closed standard
output or standard error, the mode of the files written, a file that cannot be written."""

from __future__ import annotations

import os
import stat
import subprocess
from pathlib import Path

from live_helpers import child_env, streamer_command

from streamer.formats._files import write_atomically


def test_a_reader_that_leaves_does_not_stop_the_work(tmp_path):
    """``streamer ... | head -1``: the command printed its first line, then died on BrokenPipeError with a
    traceback (exit 1) and left the rest of its work undone. Now it finishes; only its report goes nowhere."""
    out = tmp_path / "synth.c3d"
    child = subprocess.Popen(streamer_command("synth", "--seconds", "1", "-o", str(out)), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, env=child_env(), cwd=tmp_path)
    child.stdout.close()                        # the reader is gone before the command writes a line
    _, err = child.communicate(timeout=120)
    assert child.returncode == 0, err.decode()
    assert b"Traceback" not in err and out.stat().st_size > 0


def test_a_closed_standard_error_does_not_stop_the_work(tmp_path):
    """``2>&-``: the progress check asked None whether it is a terminal, and the command failed, writing nothing."""
    out = tmp_path / "synth.c3d"
    result = subprocess.run(streamer_command("synth", "--seconds", "1", "-o", str(out)), stdout=subprocess.PIPE,
                            env=child_env(), cwd=tmp_path, timeout=120, preexec_fn=lambda: os.close(2))
    assert result.returncode == 0 and out.stat().st_size > 0


def test_files_written_get_the_umasks_mode_or_keep_the_old_files(tmp_path):
    """Written through a temporary file (mkstemp: mode 0600), every output was readable by its owner only, and a
    file replaced lost its mode."""
    old = os.umask(0o022)
    try:
        fresh = tmp_path / "fresh.bin"
        write_atomically(fresh, b"x")
        assert stat.S_IMODE(fresh.stat().st_mode) == 0o644
        kept = tmp_path / "kept.bin"
        kept.write_bytes(b"old")
        kept.chmod(0o640)
        write_atomically(kept, b"new")
        assert stat.S_IMODE(kept.stat().st_mode) == 0o640 and kept.read_bytes() == b"new"
    finally:
        os.umask(old)


def test_an_output_that_cannot_be_written_is_one_line(tmp_path):
    """``report -o`` naming a file (its output is a folder) gave a FileExistsError traceback after the whole
    evaluation: now refused before any work, status 2. A file inside it that cannot be written (a folder in the
    way of report.md) gave an IsADirectoryError traceback: any file a command cannot write is one line naming it,
    status 1."""
    from live_helpers import live_files

    files = live_files()
    taken = tmp_path / "taken.c3d"
    taken.write_bytes(b"")
    blocked = tmp_path / "rep"
    (blocked / "report.md").mkdir(parents=True)
    for output, status, says in ((taken, 2, "a file is there"), (blocked, 1, "report.md")):
        result = subprocess.run(streamer_command("report", str(files["take"]), "-c", str(files["calibration"]),
                                                 "--rates", "1.5", "-o", str(output)),
                                capture_output=True, text=True, env=child_env(), cwd=tmp_path, timeout=300)
        assert result.returncode == status and "Traceback" not in result.stderr, result.stderr
        assert says in result.stderr.splitlines()[-1], result.stderr


def test_calibrate_and_solve_never_write_over_their_input(tmp_path):
    """``calibrate victim.c3d -o victim.c3d`` wrote a calibration (a zip) over the take; ``solve`` a CSV over its
    take. The output must have the command's own extension and be none of the inputs."""
    import shutil

    from live_helpers import live_files

    files = live_files()
    victim = tmp_path / "victim.c3d"
    shutil.copy(Path(__file__).resolve().parents[1] / "data" / "animface" / "JawMoCap.c3d", victim)
    before = victim.read_bytes()
    for args in (("calibrate", str(victim), "-o", str(victim)),
                 ("calibrate", str(victim), "-o", str(tmp_path / "c.txt")),
                 ("solve", str(victim), "-c", str(files["calibration"]), "-o", str(victim))):
        result = subprocess.run(streamer_command(*args), capture_output=True, text=True, env=child_env(),
                                cwd=tmp_path, timeout=120)
        assert result.returncode == 2 and "Traceback" not in result.stderr, (args, result.stderr)
    assert victim.read_bytes() == before
    csv = tmp_path / "victim.csv"
    csv.write_text("frame,time\n")
    result = subprocess.run(streamer_command("solve", str(csv), "-c", str(files["calibration"]), "-o", str(csv)),
                            capture_output=True, text=True, env=child_env(), cwd=tmp_path, timeout=120)
    assert result.returncode == 2 and "one of the inputs" in result.stderr and csv.read_text() == "frame,time\n"


def test_ctrl_c_during_exaggerate_jobs_stops_the_queued_takes(tmp_path):
    """Ctrl-C during ``exaggerate A B ... --jobs 2`` once let every queued take be written before the command
    ended (28 of 30 after the interrupt). Now the takes not started are dropped, the ones under way finish whole."""
    import shutil
    import signal
    import time

    from live_helpers import live_files

    files = live_files()
    source = Path(__file__).resolve().parents[1] / "data" / "animface" / "JawMoCap.c3d"
    takes = []
    for k in range(40):
        take = tmp_path / f"take{k:02d}.c3d"
        shutil.copy(source, take)
        takes.append(str(take))
    out = tmp_path / "out"
    child = subprocess.Popen(streamer_command("exaggerate", *takes, "-c", str(files["calibration"]), "-o", str(out),
                                              "--jobs", "2"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             env=child_env(), cwd=tmp_path)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(out.glob("*.c3d"))) < 2:
        time.sleep(0.05)
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=60)
    written = sorted(out.glob("*.c3d"))
    assert child.returncode == 130, err.decode()
    assert 2 <= len(written) <= 10, len(written)                 # those done or under way, not the queue
    assert b"Traceback" not in err and not list(out.glob(".*.tmp"))


def test_options_a_command_would_misread_are_refused_in_one_line(tmp_path):
    """Values that were taken as something else (render --fps 0 as "not given", replay --start -3 as the last
    three frames, calibrate --iterations 0 as an unfitted basis, compare --methods "" as every method) or refused
    with the wrong words (--param full_at=abc: "expected REGION=THETA") or status (exaggerate --jobs 2 with an
    unknown region: 1, against 2 without --jobs)."""
    from live_helpers import live_files

    files = live_files()
    take = str(Path(__file__).resolve().parents[1] / "data" / "animface" / "JawMoCap.c3d")
    cases = [
        (("render", "--synth", "--frame", "0", "--fps", "0", "-o", str(tmp_path / "f.png")), "--fps must be"),
        (("replay", take, "--to", "127.0.0.1:9", "--start", "-3"), "--start must not be negative"),
        (("replay", take, "--to", "127.0.0.1:9", "--frames", "0"), "--frames must be"),
        (("calibrate", take, "-o", str(tmp_path / "c.npz"), "--iterations", "0"), "--iterations must be"),
        (("calibrate", take, "-o", str(tmp_path / "c.npz"), "--tol", "-1"), "--tol must not"),
        (("compare", take, "--methods", "", "-o", str(tmp_path / "cmp")), "names no method"),
        (("exaggerate", take, "-c", str(files["calibration"]), "-o", str(tmp_path / "e.c3d"), "--param",
          "full_at=abc"), "NAME=VALUE"),
        (("exaggerate", take, take.replace("JawMoCap", "CheeksMoCap"), "-c", str(files["calibration"]), "-o",
          str(tmp_path / "jobs"), "--jobs", "2", "--region-rate", "nosuch=1"), "unknown region"),
    ]
    for args, says in cases:
        result = subprocess.run(streamer_command(*args), capture_output=True, text=True, env=child_env(),
                                cwd=tmp_path, timeout=300)
        assert result.returncode == 2 and says in result.stderr and "Traceback" not in result.stderr, \
            (args, result.returncode, result.stderr[-500:])


def test_exaggerate_never_writes_over_its_takes(tmp_path):
    """``exaggerate inplace/a.c3d inplace/b.c3d -o inplace/`` replaced both takes with their outputs."""
    import shutil

    from live_helpers import live_files

    files = live_files()
    folder = tmp_path / "inplace"
    folder.mkdir()
    source = Path(__file__).resolve().parents[1] / "data" / "animface" / "JawMoCap.c3d"
    takes = [folder / "a.c3d", folder / "b.c3d"]
    for take in takes:
        shutil.copy(source, take)
    before = [t.read_bytes() for t in takes]
    for args in (list(map(str, takes)) + ["-o", str(folder)], [str(takes[0]), "-o", str(takes[0])]):
        result = subprocess.run(streamer_command("exaggerate", *args, "-c", str(files["calibration"])),
                                capture_output=True, text=True, env=child_env(), cwd=tmp_path, timeout=120)
        assert result.returncode == 2 and "one of the inputs" in result.stderr, result.stderr
    assert [t.read_bytes() for t in takes] == before


def test_a_buffered_report_to_a_reader_that_left_is_no_error(tmp_path):
    """Without PYTHONUNBUFFERED (the usual case) the report waits in the buffer until exit, after the reader of
    ``| true`` has gone: Python's exit flush raised BrokenPipeError (status 120)."""
    env = {k: v for k, v in child_env().items() if k != "PYTHONUNBUFFERED"}
    child = subprocess.Popen(streamer_command("synth", "--seconds", "1", "-o", str(tmp_path / "s.c3d")),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=tmp_path)
    child.stdout.close()
    _, err = child.communicate(timeout=120)
    assert child.returncode == 0 and b"BrokenPipeError" not in err, err.decode()


def test_a_file_system_without_modes_still_takes_the_write(tmp_path, monkeypatch):
    """vfat and some network mounts refuse chmod: the new mode fix must not make every write fail."""
    def refuse(fd, mode):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "fchmod", refuse)
    target = tmp_path / "out.bin"
    write_atomically(target, b"data")
    assert target.read_bytes() == b"data" and not list(tmp_path.glob(".*.tmp"))
