"""A few iterations of every algorithm on the 5-link reacher give bit-identical parameters to a stored reference.

The reference (``tests/data/iteration_reference.npz``) was written by this module run as a script from the commit
before the iteration code was reorganised (issue 35, item 5), so a refactor that changes any operation or its
order fails here. Rewrite it only for a deliberate change of the numerics::

    cd /tmp && PYTHONPATH=/path/to/checkout python /path/to/checkout/tests/test_iteration_identical.py --write

Bit-identity is a promise of the same code on the same platform: the test is skipped where the torch version or
the machine architecture differ from the reference's.
"""

from __future__ import annotations

import platform
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

from sb3_diskill import BBRL, SVSL, DiSkilL
from tests.sizes import ITERATION_REFERENCE_BBRL_SIZES, ITERATION_REFERENCE_SIZES

# the small sizes are not the paper's: its settings warning says so, and is not what these tests are about
pytestmark = pytest.mark.filterwarnings("ignore::sb3_diskill.common.black_box_algorithm.PaperSettingsWarning")

REFERENCE = Path(__file__).parent / "data" / "iteration_reference.npz"
REACHER = "diskill/Reacher5L-v0"

# Small enough for a few seconds per case, large enough that every phase of an iteration runs.
DISKILL_SIZES = ITERATION_REFERENCE_SIZES
# The release's variants and the autograd references of the fused gradients, in one case.
DISKILL_VARIANTS = dict(
    expert_update_backend="autograd",
    context_update_backend="autograd",
    gating_normalization="expert_samples",
    context_ratio_normalization="expert_samples",
    baseline_window=2,
    curriculum=False,
)
BBRL_SIZES = ITERATION_REFERENCE_BBRL_SIZES
# Three iterations: the second adds a component and updates only it, the third adds one and fine-tunes all.
SVSL_SIZES = dict(samples_per_component=20, add_component_every=1, fine_tune_every=2, max_components=3)


def _record_returns(model: Any) -> list[np.ndarray]:
    """Wrap the model's ``_execute`` so that every batch of returns it gives is kept (in order)."""
    execute, batches = model._execute, []

    def recorded(contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        returns, infos = execute(contexts, params)
        batches.append(np.asarray(returns, dtype=np.float64).copy())
        return returns, infos

    model._execute = recorded
    return batches


def _run(build: Callable[[], Any], total_timesteps: int) -> dict[str, np.ndarray]:
    """Train a freshly built model and return its policy's tensors, its returns and its extra state."""
    model = build()
    batches = _record_returns(model)
    model.learn(total_timesteps)
    arrays = {f"policy.{name}": value.detach().cpu().numpy() for name, value in model.policy.state_dict().items()}
    arrays["returns"] = np.concatenate(batches)
    if hasattr(model, "return_history"):
        arrays["return_history"] = model.return_history.cpu().numpy()
    return arrays


def _diskill(policy: str, **kwargs: Any) -> Callable[[], DiSkilL]:
    return lambda: DiSkilL(policy, REACHER, seed=0, **{**DISKILL_SIZES, **kwargs})


def _bbrl() -> BBRL:
    return BBRL("MPPolicy", REACHER, seed=0, **BBRL_SIZES)


def _svsl() -> SVSL:
    return SVSL("MPPolicy", REACHER, seed=0, **SVSL_SIZES)


# name: (model builder, episodes); 48 = two Di-SkilL iterations of 3 x 8, 40 = two of BBRL, 60 = three of SVSL
CASES: dict[str, tuple[Callable[[], Any], int]] = {
    "diskill": (_diskill("MPPolicy"), 48),
    "diskill_variants": (_diskill("MPPolicy", **DISKILL_VARIANTS), 48),
    "lindiskill": (_diskill("LinearMPPolicy"), 48),
    "bbrl": (_bbrl, 40),
    "svsl": (_svsl, 60),
}


def _platform() -> str:
    return f"torch {th.__version__} on {platform.machine()}"


def write_reference(path: Path = REFERENCE) -> None:
    """Run every case and store its arrays as ``<case>/<name>`` in ``path``."""
    arrays: dict[str, np.ndarray] = {"platform": np.array(_platform())}
    for case, (build, total_timesteps) in CASES.items():
        arrays.update({f"{case}/{name}": value for name, value in _run(build, total_timesteps).items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(REFERENCE) as data:
        stored = {name: data[name] for name in data.files}
    if str(stored["platform"]) != _platform():
        pytest.skip(f"reference written with {stored['platform']}, this is {_platform()}")
    return stored


@pytest.mark.parametrize("case", list(CASES))
def test_iterations_are_bit_identical_to_the_reference(case: str, reference: dict[str, np.ndarray]) -> None:
    build, total_timesteps = CASES[case]
    arrays = _run(build, total_timesteps)
    expected = {name.split("/", 1)[1]: value for name, value in reference.items() if name.startswith(f"{case}/")}
    assert sorted(arrays) == sorted(expected)
    for name, value in arrays.items():
        assert value.dtype == expected[name].dtype, name
        equal_nan = np.issubdtype(value.dtype, np.floating)  # an unused SVSL slot may hold NaN
        assert np.array_equal(value, expected[name], equal_nan=equal_nan), f"{case}: {name} differs from the reference"


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit(f"usage: python {sys.argv[0]} --write  (rewrites {REFERENCE})")
    write_reference()
    print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size} bytes, {_platform()})")
