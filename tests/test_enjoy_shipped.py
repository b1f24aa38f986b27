"""``enjoy`` and ``record_video`` without ``-f``: the latest ``logs/`` run, else the shipped model of ``trained/``.

Every test runs in an empty working directory, so that ``logs/`` does not exist unless the test writes it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_diskill import enjoy, record_video
from sb3_diskill.zoo import ModelNotFoundError, is_shipped, model_folder, shipped_models_dirs

REPO = Path(__file__).resolve().parents[1]
TRAINED = REPO / "trained"
TT, TT_NAME = "diskill/TableTennis-v0", "diskill-TableTennis-v0"
R5L, R5L_NAME = "diskill/Reacher5L-v0", "diskill-Reacher5L-v0"


def _files(folder: Path) -> dict[str, int]:
    """Every file below ``folder`` with its size: what a command must leave as it was."""
    return {str(path.relative_to(folder)): path.stat().st_size for path in folder.rglob("*") if path.is_file()}


def test_enjoy_finds_the_shipped_model_without_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """The README's ``enjoy`` command, with no ``logs/``: the shipped TT model, named in one line."""
    monkeypatch.chdir(tmp_path)
    enjoy.main(["--algo", "diskill", "--env", TT, "-n", "2"])
    captured = capsys.readouterr()
    run = TRAINED / "diskill" / f"{TT_NAME}_1"
    assert len([line for line in captured.err.splitlines() if f"{run}/" in line]) == 1  # the model it falls back to
    assert f"Loading {run / TT_NAME}.zip" in captured.out and "2 Episodes" in captured.out
    assert not (tmp_path / "logs").exists()


def test_enjoy_prefers_a_run_in_logs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """A run of rl-zoo3's ``logs/`` comes first (the latest one, as in rl-zoo3), without a notice."""
    monkeypatch.chdir(tmp_path)
    for exp_id in (2, 3):  # rl-zoo3's run folders, here copies of the shipped model
        (tmp_path / "logs" / "diskill" / f"{TT_NAME}_{exp_id}").mkdir(parents=True)
        shutil.copy(TRAINED / "diskill" / f"{TT_NAME}_1" / f"{TT_NAME}.zip", f"logs/diskill/{TT_NAME}_{exp_id}")
    enjoy.main(["--algo", "diskill", "--env", TT, "-n", "1"])
    captured = capsys.readouterr()
    assert f"Loading logs/diskill/{TT_NAME}_3/{TT_NAME}.zip" in captured.out
    assert "shipped" not in captured.err
    assert model_folder("diskill", TT) == "logs"
    assert model_folder("diskill", TT, exp_id=1) == str(TRAINED)  # logs/ has runs 2 and 3 only


def test_no_model_names_the_folders_searched(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No run of the (algorithm, task) anywhere: our error with the folders, not rl-zoo3's bare AssertionError;
    an explicit ``-f`` is rl-zoo3's as before."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ModelNotFoundError) as caught:
        enjoy.main(["--algo", "bbrl", "--env", "diskill/MultimodalBandit-v0", "-n", "1"])
    message = str(caught.value)
    assert "bbrl on diskill/MultimodalBandit-v0" in message and "logs/bbrl/" in message
    assert all(f"{folder / 'bbrl'}/" in message for folder in shipped_models_dirs())
    assert f"{TT_NAME}_1" in message  # the shipped runs of that algorithm
    with pytest.raises(ModelNotFoundError, match=f"run folder {TT_NAME}_7"):  # a run id that is nowhere
        enjoy.main(["--algo", "diskill", "--env", TT, "--exp-id", "7"])
    with pytest.raises(AssertionError, match="The nowhere/diskill folder was not found"):
        enjoy.main(["--algo", "diskill", "--env", TT, "-f", "nowhere"])


def test_enjoy_command_error_is_one_message(tmp_path: Path) -> None:
    """``python -m sb3_diskill.enjoy`` with no model: exit status 1 and the message, no traceback."""
    environment = os.environ | {"MUJOCO_GL": "egl", "PYTHONPATH": str(REPO)}
    command = [sys.executable, "-m", "sb3_diskill.enjoy", "--algo", "svsl", "--env", TT, "-n", "1"]
    result = subprocess.run(command, cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    assert f"enjoy: no trained model of svsl on {TT}" in result.stderr
    assert f"logs/svsl/ (rl-zoo3's -f logs) and the shipped models in {TRAINED / 'svsl'}/" in result.stderr


def test_record_video_of_a_shipped_model_goes_to_videos(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, offscreen_gl: None
) -> None:
    """``record_video`` without ``-f`` records the shipped model into ``videos/``, with ``-f trained`` too; the
    tracked ``trained/`` is left as it was."""
    monkeypatch.chdir(tmp_path)
    before = _files(TRAINED)
    small = ["-n", "1", "--format", "gif", "--frame-every", "40", "--env-kwargs", "width:64", "height:48"]
    name = f"final-model-diskill-{R5L_NAME}-episode-0-to-episode-1.gif"
    path = record_video.main(["--algo", "diskill", "--env", R5L, *small])
    assert path == Path("videos") / name and path.stat().st_size > 0
    path.unlink()
    path = record_video.main(["--algo", "diskill", "--env", R5L, "-f", str(TRAINED), "--exp-id", "1", *small])
    assert path == Path("videos") / name and path.stat().st_size > 0
    assert _files(TRAINED) == before
    assert is_shipped(TRAINED / "diskill") and not is_shipped(tmp_path / "logs")
