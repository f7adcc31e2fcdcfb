"""docs/layout.md lists every module of the package, in an order that its imports follow."""

import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "srlar_jax"


def _name(path: str) -> str:
    """A module's name below srlar_jax: `train/__init__.py` -> train, `train/__main__.py` ->
    train.__main__."""
    parts = path.removesuffix(".py").split("/")
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _listed():
    text = (ROOT / "docs" / "layout.md").read_text()
    rows = re.findall(r"^\| (`[a-z_/]+\.py`(?:, `[a-z_/]+\.py`)*) \|", text, re.M)
    return [_name(m) for row in rows for m in re.findall(r"`([a-z_/]+\.py)`", row)]


def _modules():
    return {_name(p.relative_to(PACKAGE).as_posix()): p for p in PACKAGE.rglob("*.py")
            if p != PACKAGE / "__init__.py"}


def _imports(path):
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("srlar_jax"):
            out |= ({a.name for a in node.names} if node.module == "srlar_jax"
                    else {node.module.removeprefix("srlar_jax.")})
        elif isinstance(node, ast.Import):
            out |= {a.name.removeprefix("srlar_jax.") for a in node.names
                    if a.name.startswith("srlar_jax.")}
    return out


def test_every_module_is_listed_once():
    listed = _listed()
    assert sorted(listed) == sorted(_modules())


def test_modules_import_only_modules_listed_above_them():
    order, modules = _listed(), _modules()
    upward = [(m, d) for m in order for d in _imports(modules[m])
              if d in order and order.index(d) >= order.index(m)]
    assert not upward


def test_importing_the_trainer_imports_no_cli():
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-c", "import sys, srlar_jax.train; "
                        "print('loaded:', 'srlar_jax.cli' in sys.modules, 'tyro' in sys.modules)"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.splitlines()[-1] == "loaded: False False", p.stdout
