"""Issue 23, smaller points: outputs respect the umask (21), a signal at the very end of a
command still gives 128 + its number (22), an output place that cannot be made names the
option (24)."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from flatvpc.report.atomic import OutputError, atomic_dir, atomic_file


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("umask, folder_mode, file_mode", [(0o022, 0o755, 0o644),
                                                          (0o002, 0o775, 0o664),
                                                          (0o077, 0o700, 0o600)])
def test_outputs_respect_the_umask(tmp_path, umask, folder_mode, file_mode) -> None:
    """Before: folders 0700 and atomic files 0600 whatever the umask (tempfile's modes,
    kept by the rename into place)."""
    old = os.umask(umask)
    try:
        with atomic_dir(tmp_path / "out") as tmp:
            (tmp / "metrics.json").write_text("{}")
        with atomic_file(tmp_path / "cam.yaml") as tmp_file:
            tmp_file.write_text("a: 1\n")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "out") == folder_mode
    assert _mode(tmp_path / "out" / "metrics.json") == file_mode
    assert _mode(tmp_path / "cam.yaml") == file_mode


def test_an_output_file_that_cannot_be_made_names_the_option(tmp_path) -> None:
    """Before: ``calibrate-plane --out /proc/plane.yaml`` said "[Errno 2] No such file or
    directory: '/proc/.plane.yaml.partial-...'", naming neither the option nor the path."""
    target = Path("/proc/plane.yaml") if Path("/proc/self").exists() else None
    if target is None:
        pytest.skip("no /proc")
    with pytest.raises(OutputError, match=r"^--out: /proc/plane\.yaml: "), \
            atomic_file(target, "--out") as tmp:
        tmp.write_text("x")
    # without an option: an OSError as before, for the callers that decide themselves
    with pytest.raises(OSError), atomic_file(target) as tmp:
        tmp.write_text("x")


def test_calibrate_plane_out_into_proc_names_out(tmp_path, capsys) -> None:
    cv2 = pytest.importorskip("cv2")
    import numpy as np

    from flatvpc import cli
    from flatvpc.models.camera import Camera, Intrinsics
    from flatvpc.realtime.calibration import write_intrinsics_opencv
    from flatvpc.realtime.vision import render_marker_on_floor

    if not Path("/proc/self").exists():
        pytest.skip("no /proc")
    truth = Camera.from_look_at(Intrinsics(2500, 2500, 640, 480, 1280, 960), [0.25, -0.45, 0.8],
                                [0.03, 0.01], 0.15)
    cv2.imwrite(str(tmp_path / "floor.png"), render_marker_on_floor(truth, 0.2))
    write_intrinsics_opencv(tmp_path / "cam.yaml", truth.intrinsics.K, np.zeros(5), 1280, 960)
    code = cli.main(["calibrate-plane", str(tmp_path / "floor.png"), "--intrinsics",
                     str(tmp_path / "cam.yaml"), "--marker-size", "0.2", "--out",
                     "/proc/plane.yaml"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("flatvpc: error: --out: "
                                                             "/proc/plane.yaml: "), err


#: ``flatvpc scenarios`` through the console script's ``entry``, with a SIGINT sent to
#: itself at one moment of the end: just after ``main``'s guard put its handlers back, or
#: while the interpreter exits (an atexit hook, where ``table1`` spends half a second)
LATE_SIGNAL = """\
import atexit, os, signal, sys
import flatvpc.cli as cli
from flatvpc.realtime import signals
where = sys.argv[1]
if where == "guard exit":
    real_exit = signals.SignalGuard.__exit__
    def exit_then_signal(self, *exc):
        real_exit(self, *exc)
        os.kill(os.getpid(), signal.SIGINT)
    signals.SignalGuard.__exit__ = exit_then_signal
else:
    atexit.register(lambda: os.kill(os.getpid(), signal.SIGINT))
sys.argv = ["flatvpc", "scenarios"]
cli.entry()
"""


@pytest.mark.parametrize("where", ["guard exit", "interpreter exit"])
def test_a_sigint_at_the_very_end_exits_130_in_one_line(where) -> None:
    """Before: a SIGINT while the interpreter exited gave 0 (it was ignored), one in the
    instant after the guard gave a KeyboardInterrupt traceback; ``table1`` (half a second of
    exit) was seen exiting 0 after a Ctrl-C."""
    res = subprocess.run([sys.executable, "-c", LATE_SIGNAL, where], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 128 + signal.SIGINT, (res.returncode, res.stderr)
    err = res.stderr.strip().splitlines()
    assert err == ["flatvpc: interrupted by SIGINT after the outputs were complete"], err
    assert "exp1" in res.stdout  # the command's own output is whole


def test_a_late_second_signal_keeps_an_earlier_exit_code() -> None:
    """An ending that already has a code (here 2, a bad scenario name) keeps it."""
    code = LATE_SIGNAL.replace('["flatvpc", "scenarios"]', '["flatvpc", "scenario", "show", '
                               '"no-such-scenario"]')
    res = subprocess.run([sys.executable, "-c", code, "interpreter exit"], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr and "interrupted" not in res.stderr


# --------------------------------------------------------------------------- full disks (audit V1-V4, V7)
def _limited(kbytes: int):
    """A ``preexec_fn`` of ``ulimit -f KBYTES``: writes past it fail with EFBIG (Python
    ignores SIGXFSZ), as on a full disk."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (kbytes * 1024, kbytes * 1024))
    return limit


def _fault_line(res: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert res.returncode == 1, (res.returncode, res.stderr)
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("flatvpc: fault: "), res.stderr
    for needle in needles:
        assert needle in res.stderr, res.stderr


@pytest.mark.parametrize("command, kbytes", [
    (["run", "exp1", "--max-steps", "400"], 20),
    (["realtime", "--sim", "exp1", "--duration", "2", "--speedup", "20"], 5)])
def test_a_full_disk_while_writing_the_outputs_is_a_fault_naming_the_file(
        tmp_path, command, kbytes) -> None:
    """Before: ``flatvpc: error: [Errno 27] File too large``, exit 2, naming nothing."""
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "flatvpc.cli", *command, "--quiet", "--out",
                          str(out)], capture_output=True, text=True, timeout=120,
                         preexec_fn=_limited(kbytes))
    _fault_line(res, f"--out: {out}", "cannot write log.csv (File too large)",
                "nothing was written")
    assert list(tmp_path.iterdir()) == []  # the atomic folder discarded


def test_a_full_campaign_folder_is_a_fault_with_its_message_kept(capsys) -> None:
    """Before: the folder named, but exit 2 (a bad input)."""
    import errno

    from flatvpc import cli
    from flatvpc.report.campaign.results import write_error

    exc = write_error(Path("/d"), OSError(errno.EFBIG, "File too large"))
    assert cli._failure(exc) == 1
    assert capsys.readouterr().err == (
        "flatvpc: fault: --out: /d: cannot write there (File too large); the runs flushed "
        "before are kept, and the same command resumes from them\n")


@pytest.mark.parametrize("command", [["scenario", "show", "bench"], ["scenarios"]])
def test_a_full_standard_output_is_a_fault_naming_it(command) -> None:
    """Before: ``flatvpc: error: [Errno 28] No space left on device``, exit 2."""
    with open("/dev/full", "w") as full:
        res = subprocess.run([sys.executable, "-m", "flatvpc.cli", *command], stdout=full,
                             stderr=subprocess.PIPE, text=True, timeout=60)
    _fault_line(res, "flatvpc: fault: cannot write to standard output (No space left on device)")


def test_a_closed_pipe_stays_quiet() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "flatvpc.cli", "scenario", "show", "bench"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader gone before anything is written
    assert proc.stderr.read() == b"" and proc.wait(60) in (0, 128 + signal.SIGPIPE)


def test_an_unknown_flatvpc_compiled_is_refused_in_one_line(monkeypatch, capsys) -> None:
    """Before: ``FLATVPC_COMPILED=banana`` ran as "on", unsaid."""
    from flatvpc import cli

    monkeypatch.setenv("FLATVPC_COMPILED", "banana")
    assert cli.main(["scenarios"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert "FLATVPC_COMPILED='banana'" in captured.err and "0, false, no, off" in captured.err
    monkeypatch.setenv("FLATVPC_COMPILED", " Off ")
    assert cli.main(["scenarios"]) == 0


def test_an_output_file_is_checked_where_it_will_land(tmp_path) -> None:
    """Audit D1, D2. Before: ``new/../in.png`` was checked as spelled: ``Path.exists`` is
    False while ``new`` is missing, so it was neither an input nor there; once ``new`` was
    made the rename landed on the input. Now the path is judged lexically normalised and
    with its symlinks resolved."""
    from flatvpc.report.atomic import check_out_file

    src, other = tmp_path / "in.png", tmp_path / "b.yaml"
    src.write_bytes(b"pixels")
    other.write_text("b: 1\n")
    with pytest.raises(OutputError, match=r"^--out: .*new/\.\./in\.png is the input "):
        check_out_file(tmp_path / "new" / ".." / "in.png", True, "--out", inputs=(src,))
    with pytest.raises(OutputError, match=r"^--out: .*b\.yaml exists \(give --overwrite"):
        check_out_file(tmp_path / "new" / "deeper" / ".." / ".." / "b.yaml", False, "--out")
    # through a symlinked folder the kernel follows the link before the "..": realpath's way
    (tmp_path / "sub" / "deep").mkdir(parents=True)
    (tmp_path / "link").symlink_to(tmp_path / "sub" / "deep")
    beside = tmp_path / "sub" / "in.png"
    beside.write_bytes(b"pixels")
    with pytest.raises(OutputError, match="is the input"):
        check_out_file(tmp_path / "link" / ".." / "in.png", True, "--out", inputs=(beside,))
    fresh = tmp_path / "new" / ".." / "c.yaml"
    assert check_out_file(fresh, False, "--out", inputs=(src,)) == fresh
    assert not (tmp_path / "new").exists()  # nothing is created by the check


def test_overwrite_of_a_marked_output_replaces_only_a_file_flatvpc_wrote(tmp_path) -> None:
    """Audit D3. Before: ``--overwrite`` replaced any regular file. With ``marked`` (the
    calibration YAML files) only a file with flatvpc's marker line in its first lines is
    replaced (after OpenCV's ``%YAML`` header too); other outputs (JSON) are as before."""
    from flatvpc.report.atomic import FILE_MARKER, check_out_file

    ros, ocv, photo, late = (tmp_path / n for n in ("cam.yaml", "ocv.yml", "p.png", "l.yaml"))
    ros.write_text(f"{FILE_MARKER} calibrate-camera; --overwrite may replace this file\na: 1\n")
    ocv.write_text(f"%YAML:1.0\n---\n{FILE_MARKER}; --overwrite may replace this file\n")
    photo.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 64)
    late.write_text("a: 1\nb: 2\nc: 3\n" + FILE_MARKER + "\n")  # not in its first lines
    assert check_out_file(ros, True, "--out", marked=True) == ros
    assert check_out_file(ocv, True, "--out", marked=True) == ocv
    for path in (photo, late):
        with pytest.raises(OutputError, match=r"^--out: .* exists and is not a file flatvpc "
                                              r"wrote \(no '# written by flatvpc' line\)"):
            check_out_file(path, True, "--out", marked=True)
    with pytest.raises(OutputError, match=r"p\.png exists \(give --overwrite"):
        check_out_file(photo, False, "--out", marked=True)
    assert check_out_file(photo, True, "--json") == photo


def test_an_mcap_profile_without_mcap_is_refused(tmp_path):
    # the re-audit, before: --mcap-profile ros2 without --mcap wrote nothing and said nothing
    for command in (["run", "exp1"], ["realtime", "--sim", "exp1", "--duration", "1"]):
        res = subprocess.run([sys.executable, "-m", "flatvpc.cli", *command, "--mcap-profile",
                              "ros2", "--out", str(tmp_path / "o")], capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
        assert "--mcap-profile ros2 needs --mcap" in res.stderr
        assert not (tmp_path / "o").exists()


def test_an_interrupted_compile_says_what_became_of_the_cache(monkeypatch, capsys):
    # the re-audit, before: "stopped before the outputs were complete, nothing was written",
    # though --force had already emptied the cache
    from flatvpc import cli

    def interrupted(**kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_compile_step", interrupted)
    assert cli.main(["compile", "--force"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cache of the control step is incomplete" in err
