"""The package's layers: the import contract holds, and docs/architecture.md shows it.

The contract is ``[tool.importlinter]`` in pyproject.toml (import-linter): every module
imports only from the layers below its own, and no package has an import cycle between
its modules. The architecture page lists the same layers, and the functions over
100 lines and classes over 500 lines that remain, which an ast scan finds here.
"""

import ast
import re
import subprocess
import sys
from pathlib import Path

from importlinter.api import read_configuration

ROOT = Path(__file__).resolve().parents[1]
ARCHITECTURE = ROOT / "docs" / "architecture.md"
#: Longest function and class (lines, decorators excluded) outside the exception list.
MAX_FUNCTION_LINES, MAX_CLASS_LINES = 100, 500


def _contract(contract_id: str) -> dict:
    config = read_configuration(str(ROOT / "pyproject.toml"))
    (contract,) = [c for c in config["contracts_options"] if c["id"] == contract_id]
    return contract


def _fenced_block_after(heading: str) -> list[str]:
    """The lines of the first fenced block after the markdown ``heading``."""
    section = ARCHITECTURE.read_text().split(f"\n{heading}\n", 1)[1]
    match = re.search(r"```[a-z]*\n(.*?)\n```", section, re.S)
    assert match, f"no fenced block after {heading!r} in {ARCHITECTURE.name}"
    return match.group(1).split("\n")


def _long_definitions() -> set[str]:
    """``module:qualified.name`` of every function over MAX_FUNCTION_LINES lines and every
    class over MAX_CLASS_LINES lines in granular/."""
    found = set()
    for path in sorted((ROOT / "granular").rglob("*.py")):
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts)

        def visit(node: ast.AST, prefix: str, module: str = module) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    lines = child.end_lineno - child.lineno + 1
                    limit = (MAX_CLASS_LINES if isinstance(child, ast.ClassDef)
                             else MAX_FUNCTION_LINES)
                    if lines > limit:
                        found.add(f"{module}:{prefix}{child.name}")
                    visit(child, f"{prefix}{child.name}.")

        visit(ast.parse(path.read_text()), "")
    return found


def test_every_module_imports_only_from_the_layers_below_and_no_package_has_a_cycle():
    code = ("import sys; from importlinter.cli import lint_imports; "
            "sys.exit(lint_imports(no_cache=True, no_logo=True))")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    n = len(read_configuration(str(ROOT / "pyproject.toml"))["contracts_options"])
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"{n} kept, 0 broken" in run.stdout, run.stdout


def test_the_contract_declares_every_module_of_the_package():
    contract = _contract("layers")
    assert contract["type"] == "layers" and contract["containers"] == ["granular"]
    assert str(contract["exhaustive"]).lower() == "true"  # a new module needs a layer
    assert not contract.get("ignore_imports")  # no import is let through


def test_the_architecture_page_lists_the_layers_of_the_contract():
    rows = [re.split(r"\s{2,}", line.strip())[0]
            for line in _fenced_block_after("## Layers") if line.strip()]
    assert rows == list(_contract("layers")["layers"])


def test_the_architecture_page_lists_the_long_functions_and_classes_that_remain():
    text = ARCHITECTURE.read_text()
    section = text.split("\n## Long functions and classes\n", 1)[1].split("\n## ", 1)[0]
    listed = set(re.findall(r"^\| `([a-z_.]+:[A-Za-z_.]+)` \|", section, re.M))
    assert listed == _long_definitions()
