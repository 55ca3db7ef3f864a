"""The documentation: a short README, links that resolve, a page with a tested example for
every command, and a site that builds with ``mkdocs build --strict``."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
README_MAX_LINES = 350
# An example that the tests run: a fence whose info string is ``bash title="Example"``.
EXAMPLE_FENCE = re.compile(r'^```bash\s+title="Example"\s*$')


def _pages() -> list[Path]:
    return [README, *sorted(DOCS.rglob("*.md"))]


def _prose(text: str) -> str:
    """The text outside fenced code blocks and inline code spans."""
    out, fence = [], None
    for line in text.splitlines():
        m = re.match(r"^\s*(`{3,}|~{3,})", line)
        if m:
            if fence is None:
                fence = m.group(1)
            elif m.group(1).startswith(fence):
                fence = None
            continue
        if fence is None:
            out.append(re.sub(r"(`+).*?\1", "", line))
    return "\n".join(out)


LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)"
                  r"|(?:src|href)=\"([^\"]+)\"")


def relative_links(path: Path) -> list[str]:
    """Every relative link and image target in a Markdown file (no scheme, no pure anchor)."""
    targets = []
    for m in LINK.finditer(_prose(path.read_text())):
        target = m.group(1) or m.group(2)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
            continue
        targets.append(target)
    return targets


def examples(path: Path) -> list[str]:
    """The tested examples of a page: the bodies of its ``bash title="Example"`` fences."""
    found, body = [], None
    for line in path.read_text().splitlines():
        if body is None:
            if EXAMPLE_FENCE.match(line):
                body = []
        elif line.startswith("```"):
            found.append("\n".join(body))
            body = None
        else:
            body.append(line)
    return found


def commands() -> list[str]:
    """The commands of ``jaxcutin``, from its usage line (printed when no command is given)."""
    run = subprocess.run([sys.executable, "-m", "jaxcutin"], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    usage = " ".join(run.stderr.split())
    m = re.search(r"\{([a-z0-9_,-]+)\}", usage)
    assert m, f"no command list in jaxcutin's usage: {run.stderr!r}"
    return m.group(1).split(",")


def test_readme_is_short():
    n = len(README.read_text().splitlines())
    assert n <= README_MAX_LINES, (f"README.md has {n} lines, at most {README_MAX_LINES}: "
                                   "move the detail into docs/")


def test_relative_links_resolve():
    broken = []
    for page in _pages():
        for target in relative_links(page):
            file = target.split("#", 1)[0]
            if file and not (page.parent / file).exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, "links to missing files:\n" + "\n".join(broken)


def test_link_finder(tmp_path):
    text = ("[a](x.md) ![b](img/p.png) [c](https://e.org) [d](#top) `[e](no.md)` "
            '<img src="y.png">\n```\n[f](fenced.md)\n```\n[g](z.md#part)\n')
    page = tmp_path / "page.md"
    page.write_text(text)
    assert relative_links(page) == ["x.md", "img/p.png", "y.png", "z.md#part"]


def test_every_command_has_a_page_with_an_example():
    missing = []
    readme = README.read_text()
    for cmd in commands():
        page = DOCS / "commands" / f"{cmd}.md"
        if not page.exists():
            missing.append(f"{cmd}: no docs/commands/{cmd}.md")
            continue
        ex = examples(page)
        if not ex:
            missing.append(f"{cmd}: docs/commands/{cmd}.md has no ```bash title=\"Example\"")
        elif not any(f"jaxcutin {cmd}" in e for e in ex):
            missing.append(f"{cmd}: its page's example does not run `jaxcutin {cmd}`")
        if f"jaxcutin {cmd}" not in readme:
            missing.append(f"{cmd}: README.md shows no `jaxcutin {cmd}`")
        if f"commands/{cmd}.md" not in (ROOT / "mkdocs.yml").read_text():
            missing.append(f"{cmd}: not in mkdocs.yml's nav")
    assert not missing, "\n".join(missing)


def _mkdocs_missing() -> str | None:
    for module, package in [("mkdocs", "mkdocs"), ("material", "mkdocs-material"),
                            ("mkdocstrings", "mkdocstrings[python]"),
                            ("mkdocstrings_handlers.python", "mkdocstrings[python]")]:
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            found = False
        if not found:
            return (f"{package} is not installed (pip install -e '.[docs]'); the site's "
                    "strict build is not checked")
    return None


@pytest.mark.slow
def test_mkdocs_build_strict(tmp_path):
    reason = _mkdocs_missing()
    if reason:
        pytest.skip(reason)
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f",
                          str(ROOT / "mkdocs.yml"), "-d", str(tmp_path / "site")],
                         capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert (tmp_path / "site" / "index.html").exists()
    assert (tmp_path / "site" / "reference" / "api" / "index.html").exists()


EXAMPLES = [pytest.param(page, i, text, id=f"{page.stem}-{i}")
            for page in sorted((DOCS / "commands").glob("*.md"))
            for i, text in enumerate(examples(page))]


@pytest.mark.slow
@pytest.mark.parametrize(("page", "index", "script"), EXAMPLES)
def test_command_page_example_runs(page, index, script, tmp_path):
    (tmp_path / "sweeps").symlink_to(ROOT / "sweeps")  # the distributions the examples use
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}"
                                 f"{os.environ.get('PATH', '')}"}
    run = subprocess.run(["bash", "-euo", "pipefail", "-c", script], capture_output=True,
                         text=True, cwd=tmp_path, env=env, timeout=1800)
    assert run.returncode == 0, (f"{page.relative_to(ROOT)} example {index}:\n{script}\n"
                                 f"{run.stdout[-3000:]}\n{run.stderr[-3000:]}")
    assert [p for p in tmp_path.iterdir() if p.name != "sweeps"], "the example wrote nothing"
