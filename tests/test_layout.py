"""docs/layout.md lists every module of the package, in an order that its imports follow."""

import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
# python -m srlar_jax.train runs the CLI: train.main imports cli inside the function.
ALLOWED_UPWARD = {("train", "cli")}


def _listed():
    text = (ROOT / "docs" / "layout.md").read_text()
    rows = re.findall(r"^\| (`[a-z_]+\.py`(?:, `[a-z_]+\.py`)*) \|", text, re.M)
    return [m for row in rows for m in re.findall(r"`([a-z_]+)\.py`", row)]


def _imports(module):
    tree = ast.parse((ROOT / "srlar_jax" / f"{module}.py").read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("srlar_jax"):
            out |= ({a.name for a in node.names} if node.module == "srlar_jax"
                    else {node.module.split(".")[1]})
    return out


def test_every_module_is_listed_once():
    listed = _listed()
    modules = sorted(p.stem for p in (ROOT / "srlar_jax").glob("*.py") if p.stem != "__init__")
    assert sorted(listed) == modules


def test_modules_import_only_modules_listed_above_them():
    order = _listed()
    upward = [(m, d) for m in order for d in _imports(m)
              if d in order and order.index(d) >= order.index(m)]
    assert set(upward) <= ALLOWED_UPWARD, upward
