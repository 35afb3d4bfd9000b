"""Each public name has one import path: a module's __all__ lists only what it defines, and no
module imports a deformernet name just to offer it. The documented package APIs
(`deformernet.geometry`, `deformernet.perception`) are the exceptions."""

import ast
from pathlib import Path

import deformernet

ROOT = Path(deformernet.__file__).parent
PACKAGE_APIS = {"deformernet.geometry", "deformernet.perception"}


def _reexports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    imported, listed = {}, set()
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("deformernet"):
            for a in node.names:
                imported[a.asname or a.name] = node.module
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets
        ):
            listed = {e.value for e in node.value.elts if isinstance(e, ast.Constant)}
    used = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    return [
        f"{name} (from {src})"
        for name, src in imported.items()
        if not name.startswith("_") and (name in listed or name not in used)
    ]


def test_no_module_re_exports_a_name():
    found = {}
    for path in ROOT.rglob("*.py"):
        mod = ".".join(path.relative_to(ROOT.parent).with_suffix("").parts)
        mod = mod.removesuffix(".__init__")
        if mod not in PACKAGE_APIS and (names := _reexports(path)):
            found[mod] = names
    assert found == {}


def test_every_entry_point_is_in_commands():
    from deformernet.cli import COMMANDS

    assert {c.module.rpartition(".")[0] for c in COMMANDS.values()} == {"deformernet.commands"}
    assert all(
        c.func == "main" for c in COMMANDS.values() if c.module != "deformernet.commands.realworld"
    )
