"""The documentation site builds with strict warnings, the plugin guide's code runs, and
the pages that copy the code (the step order, the CLI options) say what the code says."""

import inspect
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SNIPPET = re.compile(r'^--8<-- "([^":]+)(?::([\w-]+))?"$', re.M)


def fenced_blocks(text: str, lang: str) -> list[str]:
    """The bodies of the ```lang fenced blocks of a Markdown text, in order."""
    return re.findall(rf"^```{lang}\n(.*?)^```$", text, flags=re.S | re.M)


def resolve_snippets(block: str) -> str:
    """Replace pymdownx.snippets lines (``--8<-- "path[:section]"``) by the text they include."""

    def include(m: re.Match) -> str:
        text = (ROOT / m.group(1)).read_text()
        if m.group(2):
            start, end = f"--8<-- [start:{m.group(2)}]", f"--8<-- [end:{m.group(2)}]"
            text = text.split(start, 1)[1].split("\n", 1)[1].split(end, 1)[0]
            text = text.rsplit("\n", 1)[0] + "\n"  # drop the comment's '# ' before the end
        return "\n".join(line for line in text.splitlines() if "--8<-- [" not in line)

    return SNIPPET.sub(include, block)


def test_docs_build_strictly(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f",
                           str(ROOT / "mkdocs.yml"), "-d", str(site)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log
    assert "WARNING" not in log, log
    api = (site / "api" / "index.html").read_text()
    for obj in ("granular.env.BiaxialEnv", "granular.loading.base.LoadingPath",
                "granular.drivers.gqsm.driver.GQSMDriver", "granular_proportional.Proportional",
                "granular_strainrate.StrainRate"):
        assert f'id="{obj}"' in api, obj  # generated from the docstrings
    assert not re.search(r":(class|meth|func|mod):<code>", api)  # roles dropped by the hook
    assert "mean_diameter" in api and "&lt;d&gt;" in api  # not swallowed as an HTML tag
    physics = (site / "physics" / "index.html").read_text()
    assert physics.count('class="arithmatex"') >= 10  # equations for MathJax, not code
    guide = (site / "plugins" / "index.html").read_text()
    assert "--8&lt;--" not in guide and "--8<--" not in guide  # every snippet was included
    assert "wall_forces_rate" in guide and "WallStress" in guide


def test_every_docs_page_is_in_the_nav():
    nav = (ROOT / "mkdocs.yml").read_text().split("\nnav:", 1)[1].split("\n\n", 1)[0]
    entries = re.findall(r":\s*([\w./-]+\.md)\s*$", nav, flags=re.M)
    listed = set(entries)
    assert len(entries) == len(listed), "a page appears twice in the nav"
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    assert pages - listed == set(), "pages missing from the nav of mkdocs.yml"
    assert listed - pages == set(), "nav entries without a page"


def test_plugin_guide_code_runs(tmp_path):
    text = (DOCS / "plugins.md").read_text()
    script = "\n\n".join(resolve_snippets(b) for b in fenced_blocks(text, "python"))
    (tmp_path / "guide.py").write_text(script)
    proc = subprocess.run([sys.executable, str(tmp_path / "guide.py")], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "supports only drivers ['md'], not 'gqsm'" in proc.stdout
    assert "frozen network breaks at q =" in proc.stdout


def test_plugin_guide_names_its_hooks_and_loads_a_saved_sample():
    text = (DOCS / "plugins.md").read_text()
    for hook in ("_prepare", "_on_event", "_on_step", "_on_checkpoint", "_conclude"):
        assert f"`{hook}(" in text, hook
    assert "Packing.load(" in "\n".join(fenced_blocks(text, "python"))


def test_getting_started_python_loop_shows_rearrangements(tmp_path):
    text = (DOCS / "getting-started.md").read_text()
    block = fenced_blocks(text.split("## The same from Python", 1)[1], "python")[0]
    (tmp_path / "loop.py").write_text(block)
    proc = subprocess.run([sys.executable, str(tmp_path / "loop.py")], cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    events = [line for line in proc.stdout.splitlines() if line.startswith("q = ")]
    assert int(re.search(r"^(\d+) events$", proc.stdout, re.M)[1]) == len(events) > 0


def test_build_folders_are_ignored():
    ignored = (ROOT / ".gitignore").read_text().split()
    assert {"build/", "site/"} <= set(ignored)


def test_stepping_page_copies_the_step_order_of_the_code():
    from granular.env import BiaxialEnv

    doc = inspect.getdoc(BiaxialEnv.step)
    in_code = textwrap.dedent(doc.split("::\n", 1)[1]).strip()
    page = (DOCS / "stepping.md").read_text().split("## The step order", 1)[1]
    assert fenced_blocks(page, "text")[0].strip() == in_code


def test_cli_page_documents_every_command_and_option():
    import argparse

    from granular.cli import build_parser

    page = (DOCS / "cli.md").read_text()
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        assert f"## `granular {name}`" in page, name
        section = page.split(f"## `granular {name}`", 1)[1].split("\n## ", 1)[0]
        for action in parser._actions:
            if action.dest == "help":
                continue
            flag = max(action.option_strings, key=len) if action.option_strings else action.dest
            assert f"`{flag}" in section, f"granular {name}: {flag} is not documented"


def test_architecture_page_has_the_step_order_as_pseudocode():
    text = (DOCS / "architecture.md").read_text()
    block = fenced_blocks(text.split("## The step order", 1)[1], "text")[0]
    for step in ("env.reset", "driver.advance", "on_event", "on_step", "check_driver"):
        assert step in block


def test_api_page_covers_every_module():
    page = (DOCS / "api.md").read_text()
    shown = set(re.findall(r"^::: ([\w.]+)$", page, flags=re.M))
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts)
               for p in (ROOT / "granular").rglob("*.py") if p.name != "__init__.py"}
    assert modules - shown == set(), "modules missing from docs/api.md"
