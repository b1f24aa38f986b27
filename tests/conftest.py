"""Test-wide settings and fixtures.

- Offscreen rendering: MuJoCo picks its GL backend when it is imported, so MUJOCO_GL is set here,
  before any test imports mujoco (EGL; override by exporting MUJOCO_GL, e.g. osmesa).
- One torch thread: the networks are tiny, and on a loaded 2-core machine (CI) a second torch thread
  makes small ops stall for milliseconds.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture
def offscreen_gl() -> None:
    """Skip the test where MuJoCo cannot render offscreen (no EGL or OSMesa on the machine)."""
    import mujoco  # here, not above: MUJOCO_GL must be set before mujoco is imported

    try:
        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
    except Exception as exc:  # no EGL/OSMesa on this machine
        pytest.skip(f"offscreen GL unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {exc}")
