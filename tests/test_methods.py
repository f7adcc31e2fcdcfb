"""The method table: its switches as the paper defines the methods, and the one place a method
name is read."""

import pathlib
import re

import pytest

from srlar_jax import config as config_lib, methods

PACKAGE = pathlib.Path(methods.__file__).parent


def test_switches_are_the_papers_definitions_of_the_methods():
    # Table 2's ablations: SRL-AR has both terms, each ablation one, SAC and SeRO neither.
    want = {"srlar": (True, True), "aux_only": (True, False), "kl_only": (False, True),
            "sac": (False, False), "sero": (False, False)}
    assert {name: (m.aux_reward, m.kl) for name, m in methods.METHODS.items()} == want
    assert [name for name, m in methods.METHODS.items() if m.sero] == ["sero"]
    assert set(methods.SRLAR_PROGRAM) == set(want) - {"sero"}


def test_a_block_label_names_the_beta_only_where_a_method_comes_twice():
    assert methods.block_labels(["srlar", "srlar", "sac"], [0.1, 0.01, 0.0]) == (
        "srlar beta 0.1", "srlar beta 0.01", "sac")
    assert methods.block_labels(["srlar", "kl_only"], [0.1, 0.1]) == ("srlar", "kl_only")
    assert methods.block_labels(["srlar", "kl_only"]) == ("srlar", "kl_only")  # no kl_betas
    assert methods.label_parts("srlar beta 0.01") == ("srlar", "0.01")
    assert methods.label_parts("sac") == ("sac", "")


def test_the_config_offers_exactly_the_tables_methods():
    assert set(config_lib.METHODS) == set(methods.METHODS)


def test_an_unknown_method_names_the_known_ones():
    with pytest.raises(ValueError, match="unknown method 'srl'.*srlar, aux_only"):
        methods.get("srl")


def test_no_module_but_methods_compares_a_method_name():
    names = "|".join(methods.METHODS)
    compare = re.compile(rf"""(==|!=)\s*["']({names})["']|["']({names})["']\s*(==|!=)"""
                         rf"""|method\s+(not\s+)?in\s+\(""")
    found = [f"{path.name}:{i}: {line.strip()}"
             for path in sorted(PACKAGE.rglob("*.py")) if path.name != "methods.py"
             for i, line in enumerate(path.read_text().splitlines(), 1)
             if "method" in line and compare.search(line)]
    assert not found, "\n".join(found)


def test_sac_is_plain_sac_with_one_hook():
    # No method lives inside SAC: its config holds SAC's own hyperparameters, and sac.py
    # imports nothing of the methods (Eq. 3 and SeRO's consolidation come as an actor_term).
    import ast
    import dataclasses

    from srlar_jax.sac import SACConfig

    fields = {f.name for f in dataclasses.fields(SACConfig)}
    assert not {f for f in fields if re.search(r"kl|consol|dropout|sero|aux|anchor", f)}, fields
    tree = ast.parse((PACKAGE / "sac.py").read_text())
    imported = {a.name if n.module == "srlar_jax" else n.module.split(".")[1]
                for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                and (n.module or "").startswith("srlar_jax") for a in n.names}
    assert imported <= {"networks", "replay"}, imported
