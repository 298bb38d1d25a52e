"""User-given files are read only when they are regular files (``flatvpc.files``): a FIFO
with no writer, a device, a directory or a socket is refused before ``open()``, so no reader
can hang; scenario and reference-file errors name the file and the key; shipped scenarios are
found by their exact name only."""

from __future__ import annotations

import os
import socket
import tomllib
from pathlib import Path
from typing import Any

import pytest

from flatvpc import files
from flatvpc.sim import references as refs
from flatvpc.sim import scenario as S
from tests.helpers import finishes


def one_line_error(result: Any, cls: type[BaseException] = ValueError) -> str:
    assert isinstance(result, cls), result
    msg = str(result)
    assert "\n" not in msg, msg
    return msg


# ---------------------------------------------------------------- flatvpc.files
def test_check_regular_file_accepts_a_regular_file_and_a_link_to_one(tmp_path):
    path = tmp_path / "a.txt"
    path.write_text("x")
    (tmp_path / "link").symlink_to(path)
    assert files.check_regular_file(str(path), "text file") == path
    assert files.check_regular_file(tmp_path / "link", "text file") == tmp_path / "link"


def test_check_regular_file_refuses_every_special_file(tmp_path):
    # before: the readers opened a FIFO without a writer and waited forever
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    sock_path = tmp_path / "s"
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(sock_path))
    try:
        cases = [(fifo, "a FIFO"), (Path("/dev/zero"), "a character device"),
                 (tmp_path, "a directory"), (sock_path, "a socket")]
        for path, kind in cases:
            msg = one_line_error(finishes(lambda p=path: files.check_regular_file(p, "x file"),
                                          fifo))
            assert msg == f"{path}: not a regular file ({kind})"
    finally:
        sock.close()
    with pytest.raises(files.UnusableFileError, match=r"^.*nope\.csv: no such reference file$"):
        files.check_regular_file(tmp_path / "nope.csv", "reference file")
    with pytest.raises(files.UnusableFileError, match="an empty path"):
        files.check_regular_file("", "x file")
    with pytest.raises(files.UnusableFileError, match="not a usable path"):
        files.check_regular_file("a\0b", "x file")
    with pytest.raises(TypeError, match="path must be a str or a path"):
        files.check_regular_file(3, "x file")


def test_read_bytes_bounded_checks_the_size_before_reading(tmp_path):
    path = tmp_path / "big"
    with path.open("wb") as fh:
        fh.truncate(101)
    with pytest.raises(files.UnusableFileError,
                       match=r"big: 101 bytes, larger than the limit of 100 bytes$"):
        files.read_bytes_bounded(path, 100, "x file")
    assert files.read_bytes_bounded(path, 101, "x file") == bytes(101)
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    msg = one_line_error(finishes(lambda: files.read_bytes_bounded(fifo, 100, "x file"), fifo))
    assert msg == f"{fifo}: not a regular file (a FIFO)"


def test_unreadable_file_names_what_it_is(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root reads any file")
    path = tmp_path / "secret"
    path.write_text("x")
    path.chmod(0)
    with pytest.raises(files.UnusableFileError,
                       match=r"secret: cannot read the x file \(Permission denied\)$"):
        files.read_bytes_bounded(path, 10, "x file")


def test_check_output_file_refuses_a_fifo_but_not_a_new_or_regular_file(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(files.UnusableFileError, match=r"pipe: not a regular file \(a FIFO\)$"):
        files.check_output_file(fifo, "plane file")
    assert files.check_output_file(tmp_path / "new.yaml", "plane file") == tmp_path / "new.yaml"


# ---------------------------------------------------------------- the scenario readers
def test_a_fifo_scenario_file_is_refused_at_once(tmp_path):
    # before: S.load blocked forever in open() on a FIFO with no writer
    fifo = tmp_path / "s.toml"
    os.mkfifo(fifo)
    msg = one_line_error(finishes(lambda: S.load(fifo), fifo), S.ScenarioError)
    assert msg == f"{fifo}: not a regular file (a FIFO)"


def test_a_fifo_reference_file_is_refused_at_once(tmp_path):
    # before: refs.from_csv, and a scenario with reference.file naming a FIFO, blocked forever
    fifo = tmp_path / "traj.csv"
    os.mkfifo(fifo)
    msg = one_line_error(finishes(lambda: refs.from_csv(fifo), fifo))
    assert msg == f"{fifo}: not a regular file (a FIFO)"
    data = tomllib.loads(S.shipped_text("exp1"))
    data["reference"] = {"kind": "csv", "file": "traj.csv"}
    msg = one_line_error(finishes(lambda: S.build(data, "csv.toml", tmp_path), fifo),
                         S.ScenarioError)
    assert msg == f"csv.toml: reference.file: {fifo}: not a regular file (a FIFO)"


@pytest.mark.parametrize(("file", "needle"), [
    ("", "an empty file name (give the path of a CSV file t, u_px, v_px)"),
    ("   ", "an empty file name (give the path of a CSV file t, u_px, v_px)"),
    ("missing.csv", "{base}/missing.csv: no such reference file"),
    (".", "{base}: not a regular file (a directory)"),
    ("/dev/zero", "/dev/zero: not a regular file (a character device)"),
])
def test_reference_file_errors_name_the_key(tmp_path, file, needle):
    # before: file = "" gave "reference: [Errno 21] Is a directory: '.'" (no key), a missing
    # file "reference: [Errno 2] ..."
    data = tomllib.loads(S.shipped_text("exp1"))
    data["reference"] = {"kind": "csv", "file": file}
    with pytest.raises(S.ScenarioError) as exc:
        S.build(data, "csv.toml", tmp_path)
    base = str(tmp_path) if file != "." else str(tmp_path / ".")
    assert str(exc.value) == f"csv.toml: reference.file: {needle.format(base=base)}"


def test_bad_rows_of_a_reference_file_name_the_key_and_the_line(tmp_path):
    (tmp_path / "r.csv").write_text("t,u,v\n0,300,250\n1,x,250\n")
    data = tomllib.loads(S.shipped_text("exp1"))
    data["reference"] = {"kind": "csv", "file": "r.csv"}
    with pytest.raises(S.ScenarioError) as exc:
        S.build(data, "csv.toml", tmp_path)
    assert str(exc.value) == (f"csv.toml: reference.file: {tmp_path}/r.csv: line 3: expected "
                              "numbers t, u_px, v_px")


# ---------------------------------------------------------------- shipped names only
@pytest.mark.parametrize("name", ["../scenarios/exp1", "../../../../tmp/x", "exp1.toml",
                                  "./exp1", "/etc/passwd", "EXP1", "exp1 ", "", "exp1/"])
def test_shipped_text_accepts_only_listed_names(name, tmp_path):
    # before: shipped_text("../scenarios/exp1") read the file by a path joined to the folder
    with pytest.raises(S.ScenarioError) as exc:
        S.shipped_text(name)
    assert str(exc.value) == f"no shipped scenario named {name!r} (see 'flatvpc scenarios')"
    with pytest.raises(S.ScenarioError, match="no shipped scenario named"):
        S.load_shipped(name)


def test_shipped_text_refuses_a_traversal_to_an_existing_toml(tmp_path):
    # before: any .toml on the machine was readable through a relative name
    target = tmp_path / "x.toml"
    target.write_text(S.shipped_text("exp1"))
    folder = Path(str(S._shipped_dir()))
    rel = os.path.relpath(target.with_suffix(""), folder)
    with pytest.raises(S.ScenarioError, match="no shipped scenario named"):
        S.shipped_text(rel)
    with pytest.raises(S.ScenarioError, match="no shipped scenario named"):
        S.load_shipped(rel)
    with pytest.raises(S.ScenarioError, match="no shipped scenario named"):
        S.shipped_text(None)  # type: ignore[arg-type]


def test_load_falls_back_to_a_shipped_name_only_when_exact(tmp_path, monkeypatch):
    assert S.load("exp1").spec.name == S.load_shipped("exp1").spec.name
    monkeypatch.chdir(tmp_path)
    with pytest.raises(S.ScenarioError, match=r"^\./exp1: no such scenario file$|"
                                              r"^exp1x: no such scenario file$"):
        S.load("exp1x")
    (tmp_path / "exp1").write_text("name = \n")  # a file of that name wins over the shipped one
    with pytest.raises(S.ScenarioError, match=r"^exp1: not valid TOML"):
        S.load("exp1")
    with pytest.raises(TypeError, match="path must be a str or a path"):
        S.load(None)  # type: ignore[arg-type]


def test_a_scenario_saved_with_a_bom_loads(tmp_path):
    # before: "Invalid statement (at line 1, column 1)" without saying why
    from flatvpc.sim import scenario as S

    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + S.shipped_text("exp1").encode())
    assert S.load(path).spec == S.load_shipped("exp1").spec


def test_a_folder_named_like_a_shipped_scenario_does_not_hide_it(tmp_path, monkeypatch):
    # before: "exp1: not a regular file (a directory)" after an earlier `--out exp1`
    from flatvpc.sim import scenario as S

    monkeypatch.chdir(tmp_path)
    (tmp_path / "exp1").mkdir()
    assert S.load("exp1").spec == S.load_shipped("exp1").spec
