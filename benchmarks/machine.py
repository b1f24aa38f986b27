"""One line that says what a benchmark ran on, so that timings from different machines are not compared blindly.

The torch update phases depend on the CPU's vector units (torch picks AVX-512 or AVX2 kernels at run time), the
simulator much less: two VMs of the same core count can differ by 2x in the updates and not in execution.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import mujoco
import torch as th


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform.processor()``)."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def describe_machine() -> str:
    """CPU model, cores, torch's CPU kernels (``torch.backends.cpu.get_cpu_capability``) and the versions."""
    return (
        f"{cpu_model()}, {os.cpu_count()} cores, torch {th.__version__} ({th.backends.cpu.get_cpu_capability()} "
        f"kernels, {th.get_num_threads()} threads), MuJoCo {mujoco.__version__}"
    )


if __name__ == "__main__":
    print(describe_machine())
