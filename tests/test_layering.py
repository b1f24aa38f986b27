"""The package's import layering: no module imports from a layer above its own (docs/LAYOUT.md).

Every import counts, at the top of a file or inside a function, as ``python ../shared/tools/import_cycles.py``
counts them; the test reads the files (``ast``) and imports nothing.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]

#: lowest first; a module may import from its own layer and the layers before it
LAYERS: tuple[tuple[str, ...], ...] = (
    ("sb3_diskill_envs",),
    ("sb3_diskill.saving",),
    ("sb3_diskill.moe",),
    ("sb3_diskill.analysis",),
    ("sb3_diskill.plots",),
    ("sb3_diskill.callbacks",),
    ("sb3_diskill.common",),
    ("sb3_diskill.diskill", "sb3_diskill.bbrl", "sb3_diskill.svsl"),
    (
        "sb3_diskill.zoo",
        "sb3_diskill.hyperparams_opt",
        "sb3_diskill.zoo_plots",
        "sb3_diskill.evaluate",
        "sb3_diskill.train",
        "sb3_diskill.enjoy",
        "sb3_diskill.record_video",
        "sb3_diskill.demo",
        "sb3_diskill",  # the package's __init__ gathers the algorithms
    ),
)


SOURCES = sorted(p for root in ("sb3_diskill", "sb3_diskill_envs") for p in (REPOSITORY / root).rglob("*.py"))


def layer(module: str) -> int | None:
    """Index of the layer holding ``module`` (the longest matching prefix), None outside the project."""
    best: tuple[int, int] | None = None
    for index, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and (best is None or len(prefix) > best[1]):
                best = (index, len(prefix))
    return None if best is None else best[0]


def module_name(path: Path) -> str:
    return ".".join(path.relative_to(REPOSITORY).with_suffix("").parts).removesuffix(".__init__")


MODULES = {module_name(p) for p in SOURCES}


def imported_modules(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, module) of every import in a module's source, relative imports resolved.

    :param source: the file's text
    :param module: the module's dotted name
    :param is_package: the file is a package's ``__init__.py``
    """
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            # ``from pkg import module`` imports the module: judge it by the module, not by the package
            found += [(node.lineno, f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base) for a in node.names]
    return found


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """The imports of a module from layers above its own, as "line: target"."""
    own = layer(module)
    return [
        f"{line}: {target} (layer {layer(target)} > {own})"
        for line, target in imported_modules(source, module, is_package)
        if layer(target) is not None and layer(target) > own
    ]


def test_every_module_has_a_layer():
    assert [module_name(p) for p in SOURCES if layer(module_name(p)) is None] == []


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(REPOSITORY)))
def test_no_import_from_a_higher_layer(path):
    assert upward_imports(path.read_text(), module_name(path), path.name == "__init__.py") == []


def test_the_check_finds_a_function_level_and_a_relative_upward_import():
    source = "def f():\n    from sb3_diskill.diskill import DiSkilL\n    from ..plots import plot_analysis\n"
    assert len(upward_imports(source, "sb3_diskill.moe.probe")) == 2
    assert upward_imports(source, "sb3_diskill.evaluate.probe") == []
