"""setup.sh, the step both README commands begin with: in a throwaway copy of the repository with no .venv it
makes one and installs the project (demo mode: `pip install -e .`), and a second run does nothing.

The first run is a real venv + pip install (from pip's cache where it has the wheels): about a minute or more on
a 2-core machine. The system-package step is checked with stand-ins for dpkg-query, apt-get and id on PATH, so
that no test installs anything on the machine: the real runs set PRIMITEX_SETUP_APT=0 (check, never install).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Stand-ins for the tools setup.sh asks about the machine. dpkg-query reports every package installed except
# those in $FAKE_MISSING (and owns no file, so no pythonX.Y-venv is asked for); apt-get logs its arguments.
FAKE_DPKG_QUERY = """#!/bin/sh
[ "$1" = -S ] && exit 1
for pkg; do :; done
case " $FAKE_MISSING " in *" $pkg "*) exit 1 ;; esac
printf 'install ok installed'
"""
FAKE_APT_GET = """#!/bin/sh
echo "apt-get $*" >>"$FAKE_APT_LOG"
"""


@pytest.fixture(scope="module")
def copy(tmp_path_factory) -> Path:
    """The repository's files (tracked and new, as git lists them) in a fresh folder: no .venv, no build."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout (the files to copy are the ones git lists)")
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    dest = tmp_path_factory.mktemp("repo")
    for name in filter(None, files):
        src = ROOT / name
        if src.is_file():  # a file deleted but not yet committed is still listed
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    assert not (dest / ".venv").exists()
    return dest


def run_setup(repo: Path, *args: str, timeout: float = 120, **env: str) -> subprocess.CompletedProcess:
    # The interpreter running the tests is 3.11+, so setup.sh's own version check passes; VIRTUAL_ENV is dropped so
    # that pip in the copy's .venv never sees this one's.
    full = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    full.update({"PYTHON": sys.executable, "PRIMITEX_SETUP_APT": "0", "PIP_NO_INPUT": "1"}, **env)
    return subprocess.run(["bash", str(repo / "setup.sh"), *args], cwd=repo, env=full, capture_output=True,
                          text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def fake_tools(tmp_path: Path, uid: int) -> dict[str, str]:
    """A PATH whose dpkg-query, apt-get and id are the stand-ins (id -u prints uid)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in (("dpkg-query", FAKE_DPKG_QUERY), ("apt-get", FAKE_APT_GET), ("id", f"#!/bin/sh\necho {uid}\n")):
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    return {"PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "FAKE_APT_LOG": str(tmp_path / "apt.log")}


@pytest.mark.slow
def test_setup_makes_the_venv_then_does_nothing_more(copy: Path):
    first = run_setup(copy, timeout=1200)
    out = first.stdout + first.stderr
    assert first.returncode == 0, out
    assert "setup: making .venv" in out and "setup: .venv/bin/pip install -e ." in out, out
    assert "missing system packages" not in out, out  # this machine runs the GL tests, so it has them
    primitex = copy / ".venv" / "bin" / "primitex"
    assert primitex.is_file() and os.access(primitex, os.X_OK)
    res = subprocess.run([str(primitex), "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "demo" in res.stdout, res.stdout + res.stderr

    second = run_setup(copy)
    out = second.stdout + second.stderr
    assert second.returncode == 0, out
    assert "setup: up to date (demo)" in out, out
    assert "pip" not in out and "making .venv" not in out, out


def stub_repo(tmp_path: Path) -> Path:
    """setup.sh and the files it hashes, with a .venv whose pip is a stand-in logging its arguments to pip.log."""
    repo = tmp_path / "stub"
    for name in ("setup.sh", "pyproject.toml", "client/pyproject.toml"):
        (repo / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, repo / name)
    venv_bin = repo / ".venv" / "bin"
    venv_bin.mkdir(parents=True)
    (venv_bin / "python").symlink_to(sys.executable)
    (venv_bin / "pip").write_text(f'#!/bin/sh\necho "pip $*" >>"{tmp_path}/pip.log"\n')
    (venv_bin / "pip").chmod(0o755)
    return repo


def log(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def test_setup_installs_missing_packages_as_root_with_one_update(tmp_path: Path):
    repo = stub_repo(tmp_path)
    env = fake_tools(tmp_path, uid=0)
    res = run_setup(repo, FAKE_MISSING="libgl1 libegl-mesa0", PRIMITEX_SETUP_APT="1", **env)
    assert res.returncode == 0, res.stdout + res.stderr
    assert log(tmp_path / "apt.log") == [
        "apt-get update -qq",
        "apt-get install -y -qq --no-install-recommends libegl-mesa0 libgl1",
    ]
    assert log(tmp_path / "pip.log") == ["pip install -e ."]

    # installed now: the second run asks apt-get and pip for nothing
    again = run_setup(repo, PRIMITEX_SETUP_APT="1", **env)
    assert again.returncode == 0 and "setup: up to date (demo)" in again.stdout, again.stdout + again.stderr
    assert len(log(tmp_path / "apt.log")) == 2 and len(log(tmp_path / "pip.log")) == 1


def test_setup_without_root_names_the_apt_line_and_stops(tmp_path: Path):
    repo = stub_repo(tmp_path)
    env = fake_tools(tmp_path, uid=1000)
    res = run_setup(repo, "--test", FAKE_MISSING="libgl1 chromium", PRIMITEX_SETUP_APT="1", **env)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "    sudo apt-get install --no-install-recommends libgl1 chromium\n" in res.stderr
    assert "cannot go on without libgl1" in res.stderr
    assert not log(tmp_path / "apt.log") and not log(tmp_path / "pip.log")


def test_setup_goes_on_without_the_optional_packages(tmp_path: Path):
    # chromium only serves the status-page test: without root the set-up says how to install it and goes on.
    repo = stub_repo(tmp_path)
    env = fake_tools(tmp_path, uid=1000)
    res = run_setup(repo, "--test", FAKE_MISSING="chromium", PRIMITEX_SETUP_APT="1", **env)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "    sudo apt-get install --no-install-recommends chromium\n" in res.stderr
    assert "going on without chromium" in res.stderr
    assert log(tmp_path / "pip.log") == ["pip install -e .[test] -e ./client"]
    assert not log(tmp_path / "apt.log")


def test_setup_installs_again_only_when_a_pyproject_changes(tmp_path: Path):
    repo = stub_repo(tmp_path)
    env = fake_tools(tmp_path, uid=1000)

    def setup(*args: str) -> str:
        res = run_setup(repo, *args, **env)
        assert res.returncode == 0, res.stdout + res.stderr
        return res.stdout

    setup("--test")
    # the test install includes the demo's: a demo set-up after it is up to date
    assert "setup: up to date (demo)" in setup()
    # client/ is installed only by the test mode: a change there re-installs that one
    with (repo / "client" / "pyproject.toml").open("a") as f:
        f.write("# a change\n")
    assert "setup: up to date (demo)" in setup()
    setup("--test")
    with (repo / "pyproject.toml").open("a") as f:
        f.write("# a change\n")
    setup()
    assert log(tmp_path / "pip.log") == ["pip install -e .[test] -e ./client"] * 2 + ["pip install -e ."]
