"""numba's cache of the compiled step: an unreadable cache is found, said in one line and
compiled again; ``flatvpc compile --force`` starts afresh; no writable cache falls back.

The cache of the real step is never touched (other tests load it): the damaged caches here
are those of a one-line function compiled into a temporary folder (under a second), and
the real step's code paths are driven on it, or with numba's writes refused in a
subprocess."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

numba = pytest.importorskip("numba")

from flatvpc.control import compiled  # noqa: E402
from flatvpc.control.compiled import numba_cache  # noqa: E402


@pytest.fixture
def tiny(tmp_path):
    """A module of one cached numba function in ``tmp_path``, compiled once: its module,
    and the folder numba keeps its cache in (removed afterwards when it is not under
    ``tmp_path``, as under a ``NUMBA_CACHE_DIR``)."""
    name = f"tiny_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{name}.py").write_text(textwrap.dedent("""\
        import numba

        @numba.njit(cache=True)
        def plus_one(x):
            return x + 1.0
        """))
    spec = importlib.util.spec_from_file_location(name, tmp_path / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.plus_one(1.0) == 2.0  # compiled and cached
    folder = numba_cache.cache_folder(module.plus_one)
    assert folder is not None and len(list(folder.glob(f"{name}.*.nbi"))) == 1
    yield module, folder
    if not folder.is_relative_to(tmp_path):
        shutil.rmtree(folder, ignore_errors=True)


def _fresh(module):
    """A new dispatcher of the same function: it reads the cache files again."""
    return numba.njit(cache=True)(module.plus_one.py_func)


def _files(folder: Path, module) -> tuple[Path, Path]:
    name = module.__name__
    return next(folder.glob(f"{name}.*.nbi")), next(folder.glob(f"{name}.*.nbc"))


@pytest.mark.parametrize("damage", ["truncated", "overwritten", "emptied"])
def test_an_unreadable_index_is_found_and_removed_with_its_data(tiny, damage) -> None:
    module, folder = tiny
    index, data = _files(folder, module)
    assert numba_cache.unreadable_files(folder) == []  # a healthy cache: nothing
    raw = index.read_bytes()
    index.write_bytes({"truncated": raw[:len(raw) // 2], "overwritten": b"\x00garbage" * 40,
                       "emptied": b""}[damage])
    assert numba_cache.unreadable_files(folder) == [index]
    assert numba_cache.repair(folder) == [index]
    assert not index.exists() and not data.exists()
    assert _fresh(module)(2.0) == 3.0  # compiled again, and cached again
    assert numba_cache.unreadable_files(folder) == [] and index.exists()


def test_an_unreadable_data_file_is_found_and_an_other_numbas_index_ignored(tiny) -> None:
    module, folder = tiny
    _, data = _files(folder, module)
    data.write_bytes(data.read_bytes()[:100])
    assert numba_cache.unreadable_files(folder) == [data]
    # an index of another numba version is never read further by numba: neither here
    assert numba_cache.unreadable_files(folder, version="0.0.0") == []


def test_kernels_that_fail_on_a_corrupt_cache_are_repaired_and_compiled_again(tiny) -> None:
    """``call_repairing`` (what ``compile_now`` calls): the load fails on the damaged data
    file, the folder is repaired, said once, and the kernel compiled again (with
    ``rebuild``), or ``CacheRepairedError`` raised (a controller compiles in the background)."""
    module, folder = tiny
    _, data = _files(folder, module)
    data.write_bytes(b"\x80\x05garbage")
    with pytest.raises(Exception):  # noqa: B017  numba's own load fails: the symptom
        _fresh(module)(1.0)
    said: list[str] = []
    with pytest.raises(numba_cache.CacheRepairedError):
        numba_cache.call_repairing([(_fresh(module), (1.0,))], folder, False, said.append)
    assert len(said) == 1 and "was corrupt" in said[0] and data.name in said[0]
    assert not data.exists() and _fresh(module)(1.0) == 2.0  # cached again
    data.write_bytes(b"\x80\x05garbage")  # damaged again, rebuilt this time
    kernel = _fresh(module)
    numba_cache.call_repairing([(kernel, (1.0,))], folder, True, said.append)
    assert len(said) == 2 and kernel.signatures and numba_cache.unreadable_files(folder) == []


def test_a_genuine_failure_is_raised_as_it_is(tiny) -> None:
    _, folder = tiny

    def broken(x: float) -> float:
        raise ZeroDivisionError("not the cache")

    said: list[str] = []
    with pytest.raises(ZeroDivisionError):
        numba_cache.call_repairing([(broken, (1.0,))], folder, True, said.append)
    assert said == [] and len(list(folder.glob("*.nbi"))) == 1


def test_is_cached_removes_a_corrupt_index_in_one_line_instead_of_failing(tiny, capfd) -> None:
    """Before: ``_cached`` raised ``UnpicklingError`` (an internal error in ``run``) or, for
    an emptied index, said 'not cached' and the background compilation failed on the same
    file, leaving the fallback on every later run."""
    module, folder = tiny
    index, _ = _files(folder, module)
    index.write_bytes(index.read_bytes()[:40])
    compiled.notice.cache_clear()
    capfd.readouterr()
    assert compiled._cached(_fresh(module)) is False
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "was corrupt" in err[0] and index.name in err[0], err
    assert not index.exists()


def test_a_failed_compilation_on_a_corrupt_cache_is_retried(tiny, monkeypatch) -> None:
    """The marker of a failed background compilation is honoured (no retry on every build),
    unless the cache holds unreadable files: they are removed, with the marker, and the
    compilation starts again."""
    module, folder = tiny
    started: list[list[str]] = []
    monkeypatch.setattr(compiled.subprocess, "Popen", lambda args, **kw: started.append(args))
    failed = folder / numba_cache.FAILED_MARKER
    failed.write_text("numba could not compile the control step: UnpicklingError")
    compiled._compile_in_background(module.plus_one)
    assert started == [] and failed.exists()  # a cache that reads well: the marker holds
    index, _ = _files(folder, module)
    index.write_bytes(b"")
    compiled._compile_in_background(module.plus_one)
    assert len(started) == 1 and not failed.exists() and not index.exists()
    (folder / "flatvpc-compile.lock").unlink()


def test_compile_force_empties_the_cache_before_compiling(tmp_path, monkeypatch) -> None:
    """``flatvpc compile --force``: every index and data file (and the failure marker)
    removed before the kernels are called; without it nothing is removed."""
    for name in ("a-1.py311.nbi", "a-1.py311.1.nbc", "b-2.py311.nbi", numba_cache.FAILED_MARKER):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "step.cpython-311.pyc").write_bytes(b"x")  # not numba's: kept
    seen: list[list[str]] = []
    monkeypatch.setattr(numba_cache, "cache_folder", lambda kernel: tmp_path)
    monkeypatch.setattr(numba_cache, "call_repairing", lambda calls, folder, rebuild, say:
                        seen.append(sorted(p.name for p in folder.iterdir())))
    compiled.compile_now()
    assert "a-1.py311.nbi" in seen[0]
    compiled.compile_now(force=True)
    assert seen[1] == ["step.cpython-311.pyc"]


DENY_CACHE = ("import errno, sys\n"
              "import numba.core.caching as c\n"
              "def refuse(self):\n"
              "    raise OSError(errno.EROFS, 'Read-only file system')\n"
              "c._CacheLocator.ensure_cache_path = refuse\n"
              "from flatvpc.cli import main\n"
              "sys.exit(main(sys.argv[1:]))\n")


@pytest.mark.parametrize("command", ["run", "realtime"])
def test_no_writable_cache_falls_back_in_one_line(tmp_path, command) -> None:
    """No folder numba may write its cache in (the package read-only, no user cache):
    before, ``run`` and ``realtime --sim`` ended with 'internal error: RuntimeError: cannot
    cache function 'solve_qp': no locator available'."""
    from tests.test_cli_safety import scenario_file

    scenario = scenario_file(tmp_path)
    args = (["run", str(scenario)] if command == "run" else
            ["realtime", "--sim", str(scenario), "--duration", "0.5", "--speedup", "50",
             "--quiet"])
    res = subprocess.run([sys.executable, "-c", DENY_CACHE, *args, "--out",
                          str(tmp_path / "out")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("flatvpc:")]
    assert len(lines) == 1 and "no writable folder for its cache" in lines[0], res.stderr
    assert "pure-Python" in lines[0] and "Traceback" not in res.stderr
    assert (tmp_path / "out" / "metrics.json").is_file()


# --------------------------------------------------------------------------- one cache per machine
KERNEL = textwrap.dedent("""\
    from pathlib import Path

    import numba

    from flatvpc.control.compiled.shared_cache import register

    register(Path(__file__).parent, "9.9.9")

    @numba.njit(cache=True)
    def plus_one(x):
        return x + 1.0
    """)
#: In a fresh process (another venv's first run): the folder numba caches in, and whether
#: the call loaded the machine code from it (a cache hit) rather than compiling it.
PROBE = ("import sys; sys.path.insert(0, sys.argv[1]); import kern; kern.plus_one(1.0); "
         "print(kern.plus_one.stats.cache_path, sum(kern.plus_one.stats.cache_hits.values()))")


def test_a_copy_of_the_sources_elsewhere_loads_the_cache_without_compiling(tmp_path) -> None:
    """Two installs of the same sources (two venvs: other paths, other mtimes) share one
    cache: the second loads what the first compiled. Before, numba's folder (and so its
    cache) was the sources' own ``__pycache__``, and every venv compiled again. An edit of
    a kernel module is another folder; one of a module that holds no kernel is not."""
    first, second = tmp_path / "venv1" / "compiled", tmp_path / "venv2" / "compiled"
    first.mkdir(parents=True)
    (first / "kern.py").write_text(KERNEL)
    (first / "__init__.py").write_text("")
    shutil.copytree(first, second)
    os.utime(second / "kern.py", (1e9, 1e9))
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    env.pop("NUMBA_CACHE_DIR", None)

    def probe(folder: Path) -> tuple[Path, int]:
        out = subprocess.run([sys.executable, "-c", PROBE, str(folder)], env=env, text=True,
                             capture_output=True, check=True, timeout=120).stdout.split()
        return Path(out[0]), int(out[1])

    cache, hits = probe(first)
    assert hits == 0 and cache.parent == tmp_path / "cache" / "flatvpc" / "numba"
    assert cache.name.startswith(f"9.9.9-numba{numba.__version__}-{sys.implementation.cache_tag}-")
    assert probe(second) == (cache, 1)  # found, not compiled
    from flatvpc.control.compiled.shared_cache import sources_hash

    before = sources_hash(first)
    (first / "__init__.py").write_text("# edited: holds no kernel\n")
    assert sources_hash(first) == before
    (second / "kern.py").write_text(KERNEL.replace("x + 1.0", "x + 2.0"))
    edited, hits = probe(second)
    assert edited != cache and hits == 0


def test_the_steps_kernels_use_the_shared_folder_and_numba_cache_dir_wins(tmp_path) -> None:
    from flatvpc import __version__
    from flatvpc.control.compiled import shared_cache, step

    folder = numba_cache.cache_folder(step.imc_step)
    digest = shared_cache.sources_hash(Path(step.__file__).parent)
    assert folder == shared_cache.user_cache_root() / shared_cache.folder_name(__version__, digest)
    code = ("from flatvpc.control.compiled import step; "
            "print(step.imc_step.stats.cache_path)")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "nc")}
    out = subprocess.run([sys.executable, "-c", code], env=env, text=True, capture_output=True,
                         check=True, timeout=120).stdout.strip()
    assert Path(out).parent == tmp_path / "nc"


# --------------------------------------------------------------------------- foreground compiles
@pytest.fixture
def cold(tmp_path, monkeypatch):
    """A cold cache for ``compile_foreground`` whose child compiles nothing: it removes its
    lock (``tmp_path``) and exits; the load after it is a no-op."""
    lock = tmp_path / "flatvpc-compile.lock"
    cached = iter([False, True])
    monkeypatch.setattr(compiled, "_all_cached", lambda: next(cached))
    monkeypatch.setattr(compiled, "_lock_path", lambda kernel: lock)
    monkeypatch.setattr(compiled, "_child_command", lambda lock: [
        sys.executable, "-c", "import os, sys; os.unlink(sys.argv[2])", "--lock", str(lock)])
    monkeypatch.setattr(compiled, "compile_now", lambda **kw: 0.0)
    return lock


def test_a_foreground_compile_says_so_before_and_its_elapsed_time_after(cold) -> None:
    said: list[str] = []
    ready = compiled.compile_foreground(said.append, live=False)
    assert ready.compiled and not cold.exists()
    assert len(said) == 2 and said[0].startswith("compiling the fast control step"), said
    assert said[1] == f"compiled the fast control step in {ready.seconds:.1f} s"


def test_a_warm_cache_is_loaded_without_a_line(monkeypatch) -> None:
    monkeypatch.setattr(compiled, "_child_command", lambda lock: pytest.fail("compiled"))
    said: list[str] = []
    ready = compiled.compile_foreground(said.append, live=False)
    assert not ready.compiled and said == []


INTERRUPTED = textwrap.dedent("""\
    import sys
    from flatvpc.control import compiled

    STUB = ("import os, sys, time; from pathlib import Path; "
            "import flatvpc.control.compiled.__main__ as m; "
            "m.compile_now = lambda: (Path(sys.argv[-1]).with_suffix('.started')"
            ".write_text(str(os.getpid())), time.sleep(600)); sys.exit(m.main())")
    compiled._all_cached = lambda: False
    compiled._child_command = lambda lock: [sys.executable, "-c", STUB, "--lock", str(lock)]
    from flatvpc.cli import main
    sys.exit(main(sys.argv[1:]))
    """)


def test_a_signal_during_a_compile_ends_it_in_one_line_and_records_no_failure(tmp_path) -> None:
    """Before: SIGTERM reached numba's code in ``bench``, printed "Exception ignored ...
    Interrupted: SIGTERM", then "numba could not compile"; a background compilation so
    interrupted left the marker of a failure. Now the compile runs in a child that ends with
    the signal (its lock removed, no marker) and the command exits 143 in one line."""
    import signal

    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    env.pop("NUMBA_CACHE_DIR", None)
    proc = subprocess.Popen([sys.executable, "-c", INTERRUPTED, "compile"], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not (started := list((tmp_path / "cache").rglob("*.started"))):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    child = int(started[0].read_text() or 0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    lines = err.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("flatvpc: compiling the fast control step")
    assert lines[1].startswith("flatvpc: interrupted by SIGTERM"), err
    folder = started[0].parent
    assert not (folder / "flatvpc-compile.lock").exists()
    assert not (folder / numba_cache.FAILED_MARKER).exists()
    with pytest.raises(ProcessLookupError):
        os.kill(child, 0)


def test_bench_against_casadi_without_its_extra_says_so_before_compiling(monkeypatch,
                                                                          capsys) -> None:
    from flatvpc.cli import main

    calls: list[str] = []
    monkeypatch.setattr(compiled, "compile_now", lambda **kw: calls.append("compile_now"))
    monkeypatch.setattr(compiled, "compile_foreground", lambda *a, **kw: calls.append("fg"))
    monkeypatch.setitem(sys.modules, "casadi", None)
    assert main(["bench", "--against", "casadi"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert calls == [] and len(err) == 1 and 'pip install "flatvpc[bench]"' in err[0], err


def test_a_campaign_compiles_before_its_runs_and_after_its_checks(tmp_path, monkeypatch,
                                                                  capsys) -> None:
    """Before, a first campaign ran every run on the pure-Python step (1.2 runs/s against
    5.5) while a background compilation went on, each worker saying so."""
    from flatvpc.cli import main
    from flatvpc.cli_common import UserError
    from flatvpc.report.campaign import command
    from tests.report.test_campaign import TINY

    order: list[str] = []

    def runs(*args: object, **kw: object) -> None:
        order.append("runs")
        raise UserError("stopped here")

    monkeypatch.setattr(compiled, "compile_foreground", lambda *a, **kw: order.append("compile"))
    monkeypatch.setattr(command, "run_campaign", runs)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.toml").write_text(TINY)
    (tmp_path / "file.txt").write_text("x")
    assert main(["campaign", "c.toml", "--out", "file.txt", "--quiet"]) == 2
    assert order == [] and "--out" in capsys.readouterr().err  # refused before compiling
    assert main(["campaign", "c.toml", "--out", "out", "--quiet"]) == 2
    assert order == ["compile", "runs"]


# --------------------------------------------------------------------------- audit V5-V7
TWO = textwrap.dedent("""\
    import numba

    @numba.njit(cache=True)
    def one(x):
        return x + 1.0

    @numba.njit(cache=True)
    def three(a, b, c):
        return a + b + c
    """)


def test_a_data_file_holding_another_functions_code_is_removed_and_compiled_again(
        tmp_path) -> None:
    """Audit V5: ``sqp.solve``'s data file copied over ``step.imc_step``'s reads well, so
    the scan found nothing and every load failed with ``TypeError: solve expected 4
    arguments, got 10``, which ``flatvpc compile`` (no --force) never repaired."""
    (tmp_path / "two.py").write_text(TWO)
    spec = importlib.util.spec_from_file_location("two", tmp_path / "two.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.one(1.0) == 2.0 and module.three(1.0, 2.0, 3.0) == 6.0  # both cached
    folder = numba_cache.cache_folder(module.three)
    assert folder is not None
    shutil.copy(next(folder.glob("two.one-*.nbc")), next(folder.glob("two.three-*.nbc")))
    with pytest.raises(TypeError, match="one expected 1 argument"):  # the symptom
        numba.njit(cache=True)(module.three.py_func)(1.0, 2.0, 3.0)
    said: list[str] = []
    with pytest.raises(numba_cache.CacheRepairedError):
        numba_cache.call_repairing([(numba.njit(cache=True)(module.three.py_func),
                                     (1.0, 2.0, 3.0))], folder, False, said.append)
    assert len(said) == 1 and "loaded as code that fails: TypeError" in said[0]
    assert list(folder.glob("two.three-*")) == [] and len(list(folder.glob("two.one-*"))) == 2
    kernel = numba.njit(cache=True)(module.three.py_func)  # what the compile then does
    numba_cache.call_repairing([(kernel, (1.0, 2.0, 3.0))], folder, True, said.append)
    assert len(said) == 1 and kernel(1.0, 2.0, 3.0) == 6.0 and list(folder.glob("two.three-*"))


def test_a_failure_to_compile_points_at_compile_force(monkeypatch) -> None:
    def fails(*args: object) -> None:
        raise TypeError("solve expected 4 arguments, got 10")

    monkeypatch.setattr(numba_cache, "call_repairing", fails)
    with pytest.raises(RuntimeError, match="got 10 \\(`flatvpc compile --force` rebuilds"):
        compiled.compile_now(rebuild=False)


def test_numba_cache_dir_of_a_file_and_an_unknown_flatvpc_compiled_are_said_once(
        tmp_path, monkeypatch, capfd) -> None:
    """Audit V6 and V7 (the Python API): numba ignored the file, jit.py took banana as on."""
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "file"))
    monkeypatch.setenv("FLATVPC_COMPILED", f"banana-{uuid.uuid4().hex[:6]}")
    compiled._check_environment()
    compiled._check_environment()
    err = capfd.readouterr().err.splitlines()
    assert len(err) == 2, err
    assert err[0].startswith("flatvpc: warning: FLATVPC_COMPILED='banana-") and "taken as on" in err[0]
    assert err[1] == (f"flatvpc: warning: NUMBA_CACHE_DIR={tmp_path / 'file'} is not a folder: "
                      "numba ignores it and caches the compiled step in its default folder")
