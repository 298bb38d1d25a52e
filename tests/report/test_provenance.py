"""The ``provenance`` of every output: the commit read from ``.git``'s files (no git
program), the CPU, the versions; nothing there may fail a run."""

from __future__ import annotations

import platform
from pathlib import Path

import flatvpc
from flatvpc.report.provenance import cpu_model, git_commit, provenance

SHA = "0123456789abcdef0123456789abcdef01234567"
OTHER = "fedcba9876543210fedcba9876543210fedcba98"


def checkout(root: Path, head: str, files: dict[str, str] | None = None) -> Path:
    """A fake checkout: ``root/.git`` with ``HEAD`` and ``files``, and the package folder."""
    git = root / ".git"
    (git / "refs" / "heads").mkdir(parents=True)
    (git / "HEAD").write_text(head + "\n")
    for name, text in (files or {}).items():
        path = git / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    package = root / "src" / "flatvpc"
    package.mkdir(parents=True)
    return package


def test_the_commit_of_a_branch_a_packed_ref_and_a_detached_head(tmp_path):
    assert git_commit(checkout(tmp_path / "a", "ref: refs/heads/main",
                               {"refs/heads/main": SHA + "\n"})) == SHA
    packed = f"# pack-refs with: peeled\n{OTHER} refs/heads/dev\n{SHA} refs/heads/main\n"
    assert git_commit(checkout(tmp_path / "b", "ref: refs/heads/main", {"packed-refs": packed})) == SHA
    assert git_commit(checkout(tmp_path / "c", OTHER)) == OTHER


def test_a_worktree_reads_its_branch_from_the_common_folder(tmp_path):
    main = tmp_path / "main"
    checkout(main, "ref: refs/heads/main", {"refs/heads/main": OTHER})
    wt_git = main / ".git" / "worktrees" / "wt"
    wt_git.mkdir(parents=True)
    (wt_git / "HEAD").write_text("ref: refs/heads/feature\n")
    (wt_git / "commondir").write_text("../..\n")
    (main / ".git" / "refs" / "heads" / "feature").write_text(SHA)
    wt = tmp_path / "wt"
    (wt / "src" / "flatvpc").mkdir(parents=True)
    (wt / ".git").write_text(f"gitdir: {wt_git}\n")
    assert git_commit(wt / "src" / "flatvpc") == SHA


def test_no_commit_outside_a_checkout_in_site_packages_or_from_a_broken_one(tmp_path):
    package = tmp_path / "plain" / "flatvpc"
    package.mkdir(parents=True)
    assert git_commit(package) is None
    # a venv inside a user's own repository: that repository's commit is not flatvpc's
    installed = checkout(tmp_path / "proj", OTHER).parent.parent / "venv" / "site-packages" / "f"
    installed.mkdir(parents=True)
    assert git_commit(installed) is None
    assert git_commit(checkout(tmp_path / "unborn", "ref: refs/heads/main")) is None
    assert git_commit(checkout(tmp_path / "junk", "not a sha")) is None


def test_the_cpu_model_from_cpuinfo_else_the_platform(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n")
    assert cpu_model(info) == "AMD EPYC 7B13"
    assert cpu_model(tmp_path / "missing") == (platform.processor() or platform.machine() or None)


def test_the_provenance_object():
    p = provenance(7, "compiled")
    assert list(p)[:4] == ["flatvpc", "git_commit", "seed", "step"]
    assert p["flatvpc"] == flatvpc.__version__ and p["seed"] == 7 and p["step"] == "compiled"
    assert p["python"] == platform.python_version() and p["platform"] == platform.platform()
    assert p["numba"] and p["daqp"]  # both installed in the test environment
    assert provenance(None, None)["seed"] is None
