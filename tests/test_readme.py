"""Every command the README and the docs show exists, with the options they show: `torquewatch <command>
--option …` against the CLI itself, `make <target>` against the Makefile, `python scripts/…` against the files;
and the README stays short (the reference is in docs/, the history in CHANGELOG.md)."""

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _shell_lines(page: Path):
    """The command lines of the page's ```sh blocks (comments dropped), with their line numbers."""
    inside = False
    for number, line in enumerate(page.read_text().splitlines(), 1):
        if line.startswith("```"):
            inside = line.strip() in ("```sh", "```bash", "```console") if not inside else False
            continue
        if inside:
            text = line.split(" #", 1)[0].strip()
            if text and not text.startswith("#"):
                yield number, text


def _commands(text: str):
    """The simple commands of a shell line (split at &&, ||, |, ; and &)."""
    for part in re.split(r"&&|\|\||[|;&]", text):
        try:
            words = shlex.split(part)
        except ValueError:
            words = part.split()
        words = [w for w in words if "=" not in w or w.startswith("-")] if words and "=" in words[0] else words
        if words:
            yield words


def _cli():
    import typer.main

    from torquewatch.cli import app

    return typer.main.get_command(app)


def _option_names(command) -> set[str]:
    names = set()
    for param in command.params:
        names.update(getattr(param, "opts", []))
        names.update(getattr(param, "secondary_opts", []))
    return names


def _cases():
    for page in PAGES:
        for number, text in _shell_lines(page):
            for words in _commands(text):
                yield pytest.param(words, id=f"{page.name}:{number}:{words[0]}")


@pytest.mark.parametrize("words", list(_cases()))
def test_each_shown_command_exists_with_its_options(words):
    group = _cli()
    program = words[0]
    if program == "torquewatch":
        name = words[1]
        assert name in group.commands, f"no command torquewatch {name}"
        known = _option_names(group.commands[name])
        for word in words[2:]:
            if word.startswith("--"):
                assert word.split("=", 1)[0] in known, f"torquewatch {name} has no option {word}"
    elif program == "make":
        targets = set(re.findall(r"^([A-Za-z0-9_.-]+):", (ROOT / "Makefile").read_text(), flags=re.M))
        for target in words[1:]:
            if not target.startswith("-") and "=" not in target:
                assert target in targets, f"the Makefile has no target {target}"
    elif program in ("python", "python3", "bash") and len(words) > 1 and words[1].startswith("scripts/"):
        assert (ROOT / words[1]).exists(), f"no such script {words[1]}"


def test_the_readme_is_short_and_links_pages_that_exist():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    assert text.startswith("# torquewatch\n\n```sh\nmake demo")
    for link in re.findall(r"\]\(((?:docs/)?[A-Za-z0-9_./-]+\.md)\)", text):
        assert (ROOT / link).exists(), link
    assert (ROOT / "CHANGELOG.md").exists()


def _reference_rows() -> dict[str, str]:
    """docs/api.md's command table: the row of each `torquewatch <command>`."""
    rows = {}
    for line in (ROOT / "docs" / "api.md").read_text().splitlines():
        found = re.match(r"\| `torquewatch ([a-z0-9-]+)(.*?)` \|", line)
        if found:
            rows[found.group(1)] = found.group(2)
    return rows


def test_the_cli_reference_lists_every_command_with_every_option():
    """docs/api.md's table is the command line's whole reference: a command or an option added to the CLI and
    not to the table fails here (and one the table names that the CLI lacks)."""
    group = _cli()
    rows = _reference_rows()
    assert set(rows) == set(group.commands), (set(group.commands) ^ set(rows))
    for name, command in group.commands.items():
        shown = set(re.findall(r"--[a-z0-9-]+", rows[name]))
        options = {o for p in command.params for o in (*getattr(p, "opts", []), *getattr(p, "secondary_opts", []))
                   if o.startswith("--") and o != "--help"}
        # an option with a negative form is complete when either form is shown
        missing = {o for o in options - shown
                   if not any(o in (*p.opts, *p.secondary_opts) and set(p.opts + p.secondary_opts) & shown
                              for p in command.params if getattr(p, "opts", None))}
        assert not missing, f"docs/api.md: torquewatch {name} lacks {sorted(missing)}"
        assert shown <= options, f"docs/api.md: torquewatch {name} shows {sorted(shown - options)}, which it lacks"
