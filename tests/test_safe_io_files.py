"""Files written by atomic saves (issue 36, item 9): their mode, temporary files left by a killed save, errors."""

from __future__ import annotations

import errno
import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import sb3_diskill.common.safe_io as safe_io
from sb3_diskill import DiSkilL
from sb3_diskill.common.safe_io import atomic_path, atomic_write_bytes, atomic_write_text
from tests.sizes import TINY

BANDIT = "diskill/MultimodalBandit-v0"
POSIX = pytest.mark.skipif(os.name != "posix", reason="file modes and umask are POSIX")


@pytest.fixture
def umask():
    """``os.umask``, for a test to set the process umask with; the previous umask is restored afterwards."""
    previous = os.umask(0o022)
    yield os.umask
    os.umask(previous)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or p.suffix == ".tmp")


# ------------------------------------------------------------------------------------------------------- 1. modes
@POSIX
@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002, 0o277], ids=["022", "077", "002", "277"])
def test_atomic_saves_give_the_mode_of_a_plain_open(tmp_path, umask, mask):
    umask(mask)
    with open(tmp_path / "plain.txt", "w") as file:
        file.write("x")
    expected = mode(tmp_path / "plain.txt")
    assert expected == 0o666 & ~mask
    atomic_write_text(tmp_path / "config.json", "{}")
    atomic_write_bytes(tmp_path / "model.zip", b"zip")
    with atomic_path(tmp_path / "evaluations.npz") as tmp, open(tmp, "wb") as file:
        np.savez(file, results=np.zeros(3))
    for name in ("config.json", "model.zip", "evaluations.npz"):
        assert mode(tmp_path / name) == expected, name


@POSIX
def test_replacing_a_file_gives_it_the_mode_of_a_new_file(tmp_path, umask):
    umask(0o022)
    target = tmp_path / "summary.json"
    atomic_write_text(target, "old")
    target.chmod(0o600)
    atomic_write_text(target, "new")
    assert target.read_text() == "new" and mode(target) == 0o644


@POSIX
def test_a_saved_model_is_0644_under_umask_022(tmp_path, umask):
    umask(0o022)
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY)
    model.save(tmp_path / "model")  # goes through atomic_path (BlackBoxAlgorithm.save)
    assert mode(tmp_path / "model.zip") == 0o644
    assert DiSkilL.load(tmp_path / "model.zip").num_timesteps == 0


# ---------------------------------------------------------------------------------- 2. temporaries of killed saves
KILLED_SAVE = textwrap.dedent(
    """
    import os, sys
    from sb3_diskill.common.safe_io import atomic_path
    tmp = atomic_path(sys.argv[1]).__enter__()
    tmp.write_bytes(b"x" * 1_000_000)
    os._exit(9)  # dies before the rename, running no cleanup (as SIGKILL would)
    """
)


def test_the_next_save_removes_the_temporary_file_of_a_killed_save(tmp_path):
    target = tmp_path / "model.zip"
    atomic_write_bytes(target, b"old")
    result = subprocess.run([sys.executable, "-c", KILLED_SAVE, str(target)], stderr=subprocess.PIPE)
    assert result.returncode == 9, result.stderr.decode()
    (left,) = temporaries(tmp_path)
    assert left.startswith(".model.zip.") and left.endswith(".tmp")
    assert target.read_bytes() == b"old"
    atomic_write_bytes(target, b"new")
    assert temporaries(tmp_path) == [] and target.read_bytes() == b"new"


def test_a_save_removes_only_the_temporary_files_of_its_own_target(tmp_path):
    target = tmp_path / "model.zip"
    stale = [".model.zip.k3_x9q2z.tmp", ".model.zip.0123abcd.tmp"]  # tempfile.mkstemp's names, and ours
    kept = [
        ".model.zip.x.k3_x9q2z.tmp",  # a temporary file of the target model.zip.x
        ".other.zip.k3_x9q2z.tmp",  # of another target
        ".model.zip.backup.tmp",  # not a temporary name
        ".model.zip.k3_x9q2z.tmp.bak",
        "model.zip.k3_x9q2z.tmp",
        ".model.zip",
    ]
    for name in stale + kept:
        (tmp_path / name).write_bytes(b"junk")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / ".model.zip.k3_x9q2z.tmp").write_bytes(b"junk")  # another folder
    atomic_write_bytes(target, b"data")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*kept, "model.zip", "sub"])
    assert (tmp_path / "sub" / ".model.zip.k3_x9q2z.tmp").exists()


@pytest.mark.skipif(safe_io.fcntl is None, reason="a running save is recognised by its flock")
def test_a_save_leaves_the_temporary_file_of_a_running_save_alone(tmp_path):
    target = tmp_path / "model.zip"
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"first")
        atomic_write_bytes(target, b"second")  # a concurrent save of the same target
        assert tmp.read_bytes() == b"first"
    assert target.read_bytes() == b"first" and temporaries(tmp_path) == []


def test_a_failed_rename_leaves_the_target_and_no_temporary_file(tmp_path, monkeypatch):
    target = tmp_path / "model.zip"
    atomic_write_bytes(target, b"old")

    def broken_replace(src, dst):
        raise OSError(errno.EIO, "Input/output error", src, dst)

    monkeypatch.setattr(safe_io.os, "replace", broken_replace)
    with pytest.raises(OSError):
        atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old" and temporaries(tmp_path) == []


# ------------------------------------------------------------------------------------------------------- 3. errors
def assert_names_target(error: pytest.ExceptionInfo, target: Path) -> None:
    assert str(target) in str(error.value) and ".tmp" not in str(error.value)
    assert error.value.filename == str(target) or error.value.filename is None
    assert isinstance(error.value.__cause__, OSError)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc")
def test_saving_where_no_file_can_be_created_names_the_target(tmp_path):
    target = Path("/proc/self/model.zip")
    with pytest.raises(FileNotFoundError) as error:
        atomic_write_text(target, "x")
    assert_names_target(error, target)
    assert error.value.__cause__.filename.endswith(".tmp")  # the temporary file, which the user never named
    with pytest.raises(FileNotFoundError) as error:
        DiSkilL("MPPolicy", BANDIT, seed=0, **TINY).save(target)
    assert_names_target(error, target)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs POSIX permissions, not root")
def test_saving_into_a_read_only_folder_names_the_target(tmp_path):
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(PermissionError) as error:
            atomic_write_text(folder / "summary.json", "{}")
    finally:
        folder.chmod(0o755)
    assert_names_target(error, folder / "summary.json")


def test_a_failed_rename_names_the_target(tmp_path, monkeypatch):
    target = tmp_path / "folder"
    target.mkdir()
    with pytest.raises(OSError) as error:  # a file cannot replace a folder
        atomic_write_text(target, "x")
    assert_names_target(error, target)
    assert temporaries(tmp_path) == []

    def broken_replace(src, dst):
        raise OSError("disk gone")  # no errno: the message is kept, with the target

    monkeypatch.setattr(safe_io.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk gone") as error:
        atomic_write_text(tmp_path / "config.json", "{}")
    assert_names_target(error, tmp_path / "config.json")


def test_an_error_of_the_writer_names_the_target_when_it_named_the_temporary_file(tmp_path):
    target = tmp_path / "evaluations.npz"
    with pytest.raises(PermissionError) as error, atomic_path(target) as tmp:
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp))
    assert_names_target(error, target)
    other = tmp_path / "elsewhere.txt"
    with pytest.raises(FileNotFoundError) as error, atomic_path(target):
        other.read_text()  # an error about another file is the block's own: left as it is
    assert error.value.filename == str(other) and error.value.__cause__ is None
    assert not target.exists() and temporaries(tmp_path) == []
