"""The package's layers (docs/architecture.md): a module imports only from its own layer or lower ones.

Every ``import`` and ``from ... import`` in mtnerve/ counts, at module level or inside a function, so
that a back-edge cannot hide in a function-level import. Only imports under ``if TYPE_CHECKING:`` do not
count: they name a type for the annotations and never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mtnerve"

# Lowest first. A key is a module or a package (then every module under it); the longest match names
# a module's layer. docs/architecture.md lists the same table.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("foundation", ("mtnerve.files", "mtnerve.precision", "mtnerve.fast", "mtnerve.assets")),
    ("bodies", ("mtnerve.morphology", "mtnerve.walkers", "mtnerve.bodies")),
    ("environments and graphs", ("mtnerve.envs", "mtnerve.graph")),
    ("config", ("mtnerve.models.config", "mtnerve.config")),
    ("models", ("mtnerve.models",)),
    ("training algorithm", ("mtnerve.distributed", "mtnerve.ppo", "mtnerve.sac", "mtnerve.diayn")),
    ("run state", ("mtnerve.checkpoint", "mtnerve.progress")),
    ("runs and loading", ("mtnerve.rundir", "mtnerve.train", "mtnerve.train_sac", "mtnerve.inference")),
    (
        "evaluation",
        ("mtnerve.evaluate", "mtnerve.robustness", "mtnerve.transfer", "mtnerve.skills", "mtnerve.skill_control"),
    ),
    ("entry points", ("mtnerve.cli", "mtnerve.__main__", "mtnerve")),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def layer_of(module: str) -> int:
    best, level = "", None
    for i, (_, keys) in enumerate(LAYERS):
        for key in keys:
            if (module == key or module.startswith(key + ".")) and len(key) > len(best):
                best, level = key, i
    assert level is not None, f"{module} is in no layer: add it to LAYERS and to docs/architecture.md"
    return level


def imported_modules(path: Path) -> set[str]:
    """The mtnerve modules that ``path`` imports (``from mtnerve import fast`` imports mtnerve.fast)."""
    out = set()
    for node in _runtime_nodes(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "mtnerve"}
        elif (
            isinstance(node, ast.ImportFrom)
            and node.level == 0
            and node.module
            and node.module.split(".")[0] == "mtnerve"
        ):
            subs = {f"{node.module}.{a.name}" for a in node.names} & MODULES.keys()
            out |= subs or {node.module}
    return out


def _runtime_nodes(tree: ast.AST):
    """Every node of ``tree`` except those inside ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING"):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))


def test_every_module_has_a_layer():
    for module in MODULES:
        layer_of(module)


def test_no_module_imports_from_a_higher_layer():
    wrong = []
    for module, path in sorted(MODULES.items()):
        if module == "mtnerve":
            continue  # the package root: `import mtnerve` registers the envs and offers load_policy lazily
        for target in sorted(imported_modules(path)):
            if target != "mtnerve" and layer_of(target) > layer_of(module):
                wrong.append(
                    f"{module} ({LAYERS[layer_of(module)][0]}) imports {target} ({LAYERS[layer_of(target)][0]})"
                )
    assert not wrong, "imports from a higher layer:\n" + "\n".join(wrong)


def test_the_fast_backend_imports_only_foundation_modules():
    """mtnerve/fast/ sits at the bottom: the layers above ask it whether it supports a call, and it knows
    nothing of them."""
    for module, path in MODULES.items():
        if module == "mtnerve.fast" or module.startswith("mtnerve.fast."):
            for target in imported_modules(path):
                assert layer_of(target) == 0, f"{module} imports {target}"


def test_the_check_sees_function_level_imports_and_skips_type_only_ones(tmp_path):
    source = tmp_path / "m.py"
    source.write_text(
        "from typing import TYPE_CHECKING\nfrom mtnerve import fast\nif TYPE_CHECKING:\n    from mtnerve.train import train\n"
        "def f():\n    from mtnerve.cli import main\n    import mtnerve.ppo.ppo\n"
    )
    assert imported_modules(source) == {"mtnerve.fast", "mtnerve.cli", "mtnerve.ppo.ppo"}


def _all_imports(path: Path) -> set[str]:
    """Like :func:`imported_modules`, the imports under ``if TYPE_CHECKING:`` included."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "mtnerve"}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.startswith("mtnerve"):
            subs = {f"{node.module}.{a.name}" for a in node.names} & MODULES.keys()
            out |= subs or {node.module}
    return out


def test_no_two_modules_import_each_other_even_for_types_alone():
    """A pair that imports each other (config ↔ envs.group, once) ties two layers into one: even a type-only
    import back is a sign the lower module knows the higher one's shape."""
    imports = {m: _all_imports(p) - {m, "mtnerve"} for m, p in MODULES.items() if m != "mtnerve"}
    pairs = sorted({tuple(sorted((a, b))) for a, targets in imports.items() for b in targets
                    if a in imports.get(b, set())})  # fmt: skip
    assert not pairs, f"modules that import each other: {pairs}"
