"""The front door and the docs site name only what exists: every ``eventvla`` command in README.md and
docs/ is a real CLI command whose ``--help`` works, every script and module they run is there, and every
relative link of the README resolves (the site's own links: ``make lint`` builds it in strict mode)."""

import re
import unicodedata
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from eventvla.cli import app

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]  # docs/data.md, pipelines.md: links

# `eventvla <cmd> [<sub>]`, also as `-m eventvla.cli <cmd>` and `$(which eventvla) <cmd>`
COMMAND = re.compile(r"\beventvla(?:\.cli)?\)?[ \t]+([a-z][a-z0-9-]*)(?:[ \t]+([a-z][a-z0-9-]*))?")
SCRIPT = re.compile(r"\bpython3? (benchmarks/[\w/]+\.py|tools/[\w/]+\.py)")
MODULE = re.compile(r"\bpython3? -m (eventvla[\w.]*)")
SHELL = re.compile(r"(?<![\w/.])((?:pipelines|tools)/[\w/]+\.sh)\b")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _code(text: str) -> str:
    """The page's code: fenced blocks and inline code spans, where commands are written."""
    blocks = re.findall(r"^```[^\n]*\n(.*?)^```", text, flags=re.S | re.M)
    prose = re.sub(r"^```[^\n]*\n.*?^```", "", text, flags=re.S | re.M)
    return "\n".join(blocks + re.findall(r"`([^`\n]+)`", prose))


def _documented(pattern: re.Pattern) -> dict[str, set[str]]:
    """Each match of ``pattern`` in the pages' code -> the pages naming it."""
    found: dict[str, set[str]] = {}
    for page in PAGES:
        for match in pattern.finditer(_code(page.read_text())):
            key = " ".join(g for g in match.groups() if g)
            found.setdefault(key, set()).add(page.relative_to(REPO).as_posix())
    return found


def _command_paths() -> dict[tuple[str, ...], set[str]]:
    """The documented commands as CLI paths: ``("sim", "record")``, ``("import-logs",)``; the second word
    counts only where the first is a command group (``import-logs aggregate`` is an argument). A word
    that is no command stays a path of its own, and its ``--help`` fails below."""
    groups = {name: set(getattr(c, "commands", {})) for name, c in typer.main.get_command(app).commands.items()}
    paths: dict[tuple[str, ...], set[str]] = {}
    for words, pages in _documented(COMMAND).items():
        first, *rest = words.split()
        path = (first, rest[0]) if rest and rest[0] in groups.get(first, ()) else (first,)
        paths.setdefault(path, set()).update(pages)
    return paths


def test_the_pages_name_the_main_commands():
    """The parser finds what the pages document (a regex that matched nothing would pass every check)."""
    paths = _command_paths()
    for path in [("import-logs",), ("finetune",), ("build-events",), ("train-decoder",), ("calibrate",),
                 ("export",), ("benchmark",), ("sim", "record"), ("inspect-log",), ("report",)]:
        assert path in paths, path
    assert "README.md" in paths[("import-logs",)] and "docs/importing.md" in paths[("inspect-log",)]


@pytest.mark.parametrize("path", sorted(_command_paths()), ids=" ".join)
def test_every_documented_command_exists_and_its_help_works(path):
    res = CliRunner().invoke(app, [*path, "--help"])
    assert res.exit_code == 0 and "Usage:" in res.output, (sorted(_command_paths()[path]), res.output)


def test_every_documented_script_module_and_pipeline_exists():
    scripts, modules, shells = _documented(SCRIPT), _documented(MODULE), _documented(SHELL)
    assert "benchmarks/policy_eval.py" in scripts and "eventvla.lerobot_plugin.export_policy" in modules
    assert "pipelines/embedded.sh" in shells
    missing = [f"{s} ({sorted(p)})" for s, p in {**scripts, **shells}.items() if not (REPO / s).is_file()]
    missing += [f"-m {m} ({sorted(p)})" for m, p in modules.items() if not _runnable(m)]
    assert not missing, missing


def _runnable(module: str) -> bool:
    """``python -m module`` has a file to run (found on disk: importing the plugin's parent package
    would import lerobot, half a minute)."""
    path = REPO.joinpath(*module.split("."))
    return path.with_suffix(".py").is_file() or (path / "__main__.py").is_file()


def _slug(heading: str) -> str:
    """Python-Markdown's toc slug (what mkdocs and, for these headings, GitHub give a heading)."""
    text = unicodedata.normalize("NFKD", heading).encode("ascii", "ignore").decode()
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def _anchors(page: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
    return {_slug(h) for h in re.findall(r"^#{1,6} (.+)$", text, flags=re.M)}


def test_every_relative_link_of_the_readme_resolves():
    links = LINK.findall((REPO / "README.md").read_text())
    relative = [t for t in links if not re.match(r"[a-z]+:", t)]
    assert len(relative) >= 10 and any("#" in t for t in relative)
    for target in relative:
        path, _, anchor = target.partition("#")
        file = (REPO / path).resolve()
        assert file.exists(), f"README.md links to {target}: no such file"
        if anchor:
            assert anchor in _anchors(file), f"README.md links to {target}: {path} has no heading '#{anchor}'"


def test_the_readme_stays_a_front_door():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert "## Results" in text  # the slot that the default run's table lives in
