"""The docs held to the code: the generated references are current (`scripts/reference_docs.py
--check`) and complete, the README stays short, and every link between the docs lands on a file
and a heading that exist."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

from tcsm.schemas.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
README = ROOT / "README.md"


def test_the_generated_references_are_current():
    result = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "reference_docs.py"), "--check"],
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr


def _parsers(parser: argparse.ArgumentParser, name: str = "tcsm"):
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _parsers(sub, f"{name} {sub_name}")


def test_the_cli_reference_has_every_command_and_option():
    reference = (DOCS / "CLI.md").read_text()
    commands = list(_parsers(build_parser()))[1:]
    assert len(commands) >= 12
    for name, parser in commands:
        match = re.search(rf"^## {re.escape(name)}\n\n```text\n(.*?)^```", reference, re.M | re.S)
        assert match, f"docs/CLI.md has no section for {name}"
        for action in parser._actions:
            for option in action.option_strings:
                assert option in match.group(1), f"docs/CLI.md's {name} lacks {option}"


def test_the_api_reference_has_every_route_and_operation():
    from tcsm.schemas.operations import OPERATIONS
    from tcsm.server.app import create_app

    reference = (DOCS / "API.md").read_text()
    paths = create_app().openapi()["paths"]
    assert len(paths) >= 15
    for path, operations in paths.items():
        for method in operations:
            assert f"`{method.upper()} {path}`" in reference, (
                f"docs/API.md lacks {method.upper()} {path}"
            )
    for name, operation in OPERATIONS.items():
        assert f"\n## {name}\n" in reference, f"docs/API.md lacks the operation {name}"
        if operation.params is not None:
            section = reference.split(f"\n## {name}\n", 1)[1].split("\n## ", 1)[0]
            for parameter in operation.params.model_fields:
                assert f"| `{parameter}` |" in section, f"docs/API.md's {name} lacks {parameter}"


def test_the_settings_reference_has_every_setting_with_its_default():
    import dataclasses
    import inspect

    from tcsm.agent.nav.navigator import AgentSettings
    from tcsm.server.map_types import MapSettings
    from tcsm.server.settings import ServerSettings
    from tcsm.server.store import Store

    reference = (DOCS / "SETTINGS.md").read_text()
    tables = {
        title: dict(re.findall(r"^\| `([a-z_]+)` \| `([^`]*)` \|", body, re.M))
        for title, body in re.findall(r"^## (.+?)\n(.*?)(?=^## |\Z)", reference, re.M | re.S)
    }
    expected = {
        "Agent settings": {f.name: f.default for f in dataclasses.fields(AgentSettings)},
        "Map settings": {f.name: f.default for f in dataclasses.fields(MapSettings)},
        "Store settings": {
            name: p.default for name, p in inspect.signature(Store).parameters.items()
        },
        "Server settings": {name: f.default for name, f in ServerSettings.model_fields.items()},
    }
    for title, fields in expected.items():
        assert tables.get(title, {}) == {name: str(default) for name, default in fields.items()}, (
            title
        )


def test_the_readme_is_a_way_in_not_the_reference():
    lines = README.read_text().splitlines()
    assert 100 <= len(lines) <= 250, f"README.md has {len(lines)} lines"
    headings = [line for line in lines if line.startswith("## ")]
    assert "## Quick start" in headings and "## Connect your robot" in headings


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but `-` and `_` dropped, spaces as
    `-`."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.M | re.S)  # no headings in code
    return {_anchor(h) for h in re.findall(r"^#+ (.+)$", text, re.M)}


def test_every_link_between_the_docs_lands():
    pages = [README, *sorted(DOCS.glob("*.md"))]
    checked = 0
    for page in pages:
        text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.M | re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue  # another site
            file_part, _, anchor = target.partition("#")
            landing = (page.parent / file_part).resolve() if file_part else page
            assert landing.exists(), (
                f"{page.relative_to(ROOT)} links to {target}, which is not there"
            )
            if anchor and landing.suffix == ".md":
                assert anchor in _anchors(landing), (
                    f"{page.relative_to(ROOT)} links to {target}: {landing.name} has no such "
                    "heading"
                )
            checked += 1
    assert checked >= 30
