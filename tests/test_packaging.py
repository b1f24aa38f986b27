"""The wheel that ``pip install`` builds: every module and data file is in it, and the installed package works.

The editable install of a checkout reads the assets and YAML files from the source tree, so a data file missing from
``[tool.setuptools.package-data]`` would pass every other test and break every ``pip install`` elsewhere. Here the
wheel is built from a copy of the project (setuptools, no network: ``--no-build-isolation``), unpacked, and imported
in a fresh interpreter that sees the wheel's files before the checkout's.
"""

import json
import math
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sb3_diskill", "sb3_diskill_envs")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The project's wheel, built from a copy of what setuptools reads (the checkout stays untouched)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    for package in PACKAGES:
        shutil.copytree(ROOT / package, src / package, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    out = tmp_path_factory.mktemp("wheel")
    cmd = [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q", "-w", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300)
    (path,) = out.glob("sb3_diskill-*.whl")
    return path


def _tracked_package_files() -> set[str]:
    """Every file of the two packages in the checkout (no caches), as paths relative to the root."""
    return {
        p.relative_to(ROOT).as_posix()
        for package in PACKAGES
        for p in (ROOT / package).rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
    }


def test_wheel_holds_every_module_and_data_file(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = _tracked_package_files() - names
    assert not missing, f"files of the packages that the wheel lacks (package-data in pyproject.toml?): {missing}"
    # what the wheel must hold besides the code, named so that a glob that matches nothing cannot pass unseen
    for data in ("sb3_diskill/py.typed", "sb3_diskill_envs/py.typed", "sb3_diskill/hyperparams/diskill.yml"):
        assert data in names
    assert any(n.startswith("sb3_diskill_envs/assets/") and n.endswith(".xml") for n in names)
    # nothing outside the two packages (tests, results, trained models, benchmarks) is shipped
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == set(PACKAGES)


def test_wheel_metadata_declares_the_lower_bounds(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as zf:
        (meta_name,) = [n for n in zf.namelist() if n.endswith(".dist-info/METADATA")]
        meta = zf.read(meta_name).decode()
    requires = [line.split(":", 1)[1].strip() for line in meta.splitlines() if line.startswith("Requires-Dist:")]
    # torch: only the real lower bound, no pin and no cap (users elsewhere bring their own build)
    assert [r for r in requires if re.split(r"[<>=!~;\[ ]", r)[0] == "torch"] == ["torch>=1.13"]
    assert "License-Expression: MIT" in meta


def test_installed_wheel_registers_and_runs_every_task(wheel: Path, tmp_path: Path) -> None:
    """The unpacked wheel, first on ``sys.path``: its envs load their XML, its zoo reads its YAML, a model learns."""
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    script = """
import json, sys
import gymnasium as gym
import numpy as np
import sb3_diskill, sb3_diskill_envs
from sb3_diskill import DiSkilL
from sb3_diskill.common.paper_settings import paper_hyperparams

ids = sorted(sb3_diskill_envs.BLACK_BOX_IDS) + sorted(sb3_diskill_envs.STEP_BASED_IDS)
returns = {}
for env_id in ids:
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    _, reward, *_ = env.step(np.zeros(env.action_space.shape, dtype=env.action_space.dtype))
    returns[env_id] = float(reward)
    env.close()
kwargs, budget = paper_hyperparams("diskill", "diskill/TableTennis-v0")
model = DiSkilL("MPPolicy", "diskill/MultimodalBandit-v0", num_experts=2, samples_per_expert=4,
                context_batch_size=32, expert_epochs=1, critic_epochs=1, context_epochs=1, seed=0)
model.learn(16)
print(json.dumps({"files": [sb3_diskill.__file__, sb3_diskill_envs.__file__], "returns": returns,
                  "paper_budget": budget, "paper_experts": kwargs["num_experts"]}))
"""
    env = {**os.environ, "PYTHONPATH": str(site), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    for path in result["files"]:  # the wheel's modules, not the checkout's
        assert Path(path).is_relative_to(site), path
    assert len(result["returns"]) == 11
    assert all(math.isfinite(r) for r in result["returns"].values())
    assert result["paper_budget"] > 0 and result["paper_experts"] >= 1
