"""The import layers of README "Layout": a module imports only from layers below its own.

Read from the source with `ast`, so every import counts, also those inside functions (which
the code uses to keep `--help` and the runtime light). Within a layer, groups are independent:
training and the simulator core do not import each other, nor do the bundle builder and
calibration. A module may import its own group freely.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("forcewatch", "pipeline", "training", "export", "sim_collect")

# Bottom to top; each layer is a tuple of independent groups, each group a tuple of prefixes.
LAYERS: tuple[tuple[tuple[str, ...], ...], ...] = (
    (("forcewatch.base", "forcewatch.__init__"),),
    (("pipeline",),),
    (("export.runtime", "export.errors", "export.__init__"),),
    (("training",), ("sim_collect",)),
    (("export.builder",), ("export.calibration",)),
    (("sim_collect.closed_loop",),),
    (
        (
            "forcewatch.cli",
            "forcewatch.commands",
            "forcewatch.__main__",
            "forcewatch.incremental",
            "forcewatch.summary",
        ),
    ),
)

# The runtime a controller process links: none of these may be imported there, at any depth of
# a function body (the bundle is run with onnxruntime and numpy only).
HEAVY = ("torch", "lightning", "mujoco", "matplotlib", "training", "sim_collect")


def _module_name(path: Path) -> str:
    """Dotted name of a source file; a package's `__init__.py` is `pkg.__init__`."""
    return ".".join(path.relative_to(REPO).with_suffix("").parts)


def _matches(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _place(module: str) -> tuple[int, int]:
    """(layer, group) of a module: the longest matching prefix wins."""
    best: tuple[int, int, int] | None = None
    for layer, groups in enumerate(LAYERS):
        for group, prefixes in enumerate(groups):
            for prefix in prefixes:
                if _matches(module, prefix) and (best is None or len(prefix) > best[2]):
                    best = (layer, group, len(prefix))
    if best is None:
        raise AssertionError(f"{module} is in no layer of LAYERS: add it")
    return best[0], best[1]


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) of every import in a file, relative imports resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = _module_name(path).rsplit(".", 1)[0]  # `from . import x` is relative to it
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                base = f"{base}.{node.module}" if node.module else base
            # `from pkg import mod` imports the module pkg.mod when there is one.
            found += [(node.lineno, _target(f"{base}.{a.name}", base)) for a in node.names]
    return [(line, _target(name, name)) for line, name in found]


def _target(name: str, otherwise: str) -> str:
    """The source an import name loads: a module, a package's `__init__`, else `otherwise`."""
    where = REPO / name.replace(".", "/")
    if where.with_suffix(".py").exists():
        return name
    if (where / "__init__.py").exists():
        return f"{name}.__init__"
    return otherwise


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))


def test_every_import_points_down_or_within_its_group() -> None:
    upward: list[str] = []
    for path in _sources():
        module = _module_name(path)
        layer, group = _place(module)
        for line, target in _imports(path):
            if target.split(".")[0] not in PACKAGES:
                continue
            t_layer, t_group = _place(target)
            if t_layer > layer or (t_layer == layer and t_group != group):
                upward.append(f"{path.relative_to(REPO)}:{line}: {module} imports {target}")
    assert not upward, "imports against the layers:\n" + "\n".join(upward)


def test_the_runtime_imports_nothing_heavy() -> None:
    bad: list[str] = []
    for path in sorted((REPO / "export" / "runtime").rglob("*.py")):
        for line, target in _imports(path):
            if target.split(".")[0] in HEAVY:
                bad.append(f"{path.relative_to(REPO)}:{line}: {target}")
    assert not bad, "the runtime imports:\n" + "\n".join(bad)


def test_the_base_imports_nothing_of_ours() -> None:
    ours = [
        f"{path.relative_to(REPO)}:{line}: {target}"
        for path in sorted((REPO / "forcewatch" / "base").rglob("*.py"))
        for line, target in _imports(path)
        if target.split(".")[0] in PACKAGES and not target.startswith("forcewatch.base.")
    ]
    assert not ours, "forcewatch.base imports:\n" + "\n".join(ours)


@pytest.mark.parametrize(
    ("source", "target"),
    [
        ("export/runtime/detector.py", "sim_collect.runner"),
        ("pipeline/ingest.py", "forcewatch.commands.dataset"),
        ("training/mixture.py", "sim_collect.scene"),
        ("export/calibration/evaluate.py", "export.builder.build"),
    ],
)
def test_an_upward_or_sideways_import_is_caught(source: str, target: str) -> None:
    """The check itself: each of these would be a violation of LAYERS."""
    module = _module_name(REPO / source)
    layer, group = _place(module)
    t_layer, t_group = _place(target)
    assert t_layer > layer or (t_layer == layer and t_group != group)
