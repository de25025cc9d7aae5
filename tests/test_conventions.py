"""The project's layout rules (docs/ARCHITECTURE.md "Layout"), and the README held to the code."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from tcsm.schemas.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
README = (ROOT / "README.md").read_text()
ARCHITECTURE = (ROOT / "docs" / "ARCHITECTURE.md").read_text()


def layout_table() -> dict[str, tuple[str, set[str], set[str] | None]]:
    """docs/ARCHITECTURE.md's layout table: folder -> (package, the tcsm packages it may import,
    the only third-party imports it may use, or None where any declared dependency will do)."""
    section = re.search(r"^## Layout\n(.*?)(?=^## )", ARCHITECTURE, re.M | re.S)
    assert section, "docs/ARCHITECTURE.md has no '## Layout' section"
    rows = {}
    for line in section.group(1).splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) != 5 or not cells[0].startswith("`"):
            continue
        folder, package, _, project, other = cells
        third_party = set(re.findall(r"`([\w.]+)`", other)) if other.endswith("only") else None
        rows[folder.strip("`/")] = (
            package.strip("`"),
            set(re.findall(r"`(tcsm\.\w+)`", project)),
            third_party,
        )
    assert rows, "docs/ARCHITECTURE.md's layout table has no rows"
    return rows


LAYOUT = layout_table()
FOLDERS = {folder: package for folder, (package, _, _) in LAYOUT.items()}
# Third-party packages only the benchmarks need (the `bench` extra): no other package imports them.
BENCH_ONLY_THIRD_PARTY = {"psutil", "playwright"}


def python_files(folder: str):
    return sorted((ROOT / folder).rglob("*.py"))


def imported_modules(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module


def test_every_subpackage_on_disk_is_listed_in_pyproject():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    package_dir = PYPROJECT["tool"]["setuptools"]["package-dir"]
    for folder, package in FOLDERS.items():
        assert package_dir[package] == folder
        for init in (ROOT / folder).rglob("__init__.py"):
            relative = init.parent.relative_to(ROOT / folder)
            name = ".".join((package, *relative.parts)) if relative.parts else package
            assert name in listed, (
                f"{name} is on disk but not in [tool.setuptools] packages: the wheel would drop it"
            )
    assert not (ROOT / "tests" / "__init__.py").exists()


def test_no_bare_imports_of_the_folders():
    banned = PYPROJECT["tool"]["ruff"]["lint"]["flake8-tidy-imports"]["banned-api"]
    assert set(FOLDERS) <= set(banned)
    for path in sorted(ROOT.rglob("*.py")):
        if any(
            part.startswith(".") or part in {"build", "dist"}
            for part in path.relative_to(ROOT).parts
        ):
            continue
        for module in imported_modules(path):
            assert module.split(".")[0] not in FOLDERS, (
                f"{path.relative_to(ROOT)} imports bare {module!r}"
            )


def test_ruff_rejects_a_bare_import(tmp_path):
    # The banned-api rule really fires with the project's configuration.
    probe = tmp_path / "probe.py"
    probe.write_text("import server\nfrom schemas.frame import Frame\n")
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "ruff",
            "check",
            "--config",
            str(ROOT / "pyproject.toml"),
            "--no-cache",
            "--select",
            "TID251",
            str(probe),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert result.stdout.count("TID251") == 2


def test_the_layout_table_names_every_package_pyproject_maps():
    package_dir = PYPROJECT["tool"]["setuptools"]["package-dir"]
    assert {package: folder for folder, package in FOLDERS.items()} == package_dir


@pytest.mark.parametrize("folder", sorted(FOLDERS))
def test_packages_import_only_what_the_architecture_allows(folder):
    _, allowed, third_party = LAYOUT[folder]
    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    for path in python_files(folder):
        for module in imported_modules(path):
            top = module.split(".")[0]
            if top == "tcsm":
                package = ".".join(module.split(".")[:2])
                assert package in allowed, f"{path.relative_to(ROOT)} imports {module}"
            elif third_party is not None:
                assert top in stdlib | third_party, f"{path.relative_to(ROOT)} imports {module}"
            if folder != "bench":
                assert top not in BENCH_ONLY_THIRD_PARTY, (
                    f"{path.relative_to(ROOT)} imports {module}"
                )


def test_every_reference_to_the_architecture_names_a_section_it_has():
    sections = set(re.findall(r"^## (.+)$", ARCHITECTURE, re.M))
    for path in sorted(ROOT.glob("*/**/*.py")):
        if (
            path.relative_to(ROOT).parts[0] in {"build", "dist"}
            or path.name == "test_conventions.py"
        ):
            continue
        text = path.read_text()
        assert "ARCHITECTURE.md" not in text.replace("docs/ARCHITECTURE.md", ""), (
            f"{path.relative_to(ROOT)} cites ARCHITECTURE.md without its path, docs/ARCHITECTURE.md"
        )
        # A citation may wrap onto the next line of its comment or docstring.
        for cited in re.findall(r'docs/ARCHITECTURE\.md\s+(?:#\s*)?"([^"]+)"', text):
            cited = " ".join(re.sub(r"\n\s*#", " ", cited).split())
            assert cited in sections, (
                f'{path.relative_to(ROOT)} cites docs/ARCHITECTURE.md "{cited}", which it lacks'
            )


def cli_commands() -> dict:
    parser = build_parser()
    actions = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    return dict(actions[0].choices) if actions else {}


def readme_section(title: str) -> str:
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", README, re.M | re.S)
    assert match, f"README has no '## {title}' section"
    return match.group(1)


def quick_start_commands() -> list[str]:
    block = re.search(r"```(?:bash|sh)?\n(.*?)```", readme_section("Quick start"), re.S)
    assert block, "README's Quick start has no code block"
    return [
        line for line in block.group(1).splitlines() if line.strip() and not line.startswith("#")
    ]


def test_quick_start_is_two_commands_and_ci_runs_the_test_one():
    commands = quick_start_commands()
    assert len(commands) == 2, commands
    install_and_run, install_and_test = commands
    assert "pip install" in install_and_run and "tcsm " in install_and_run
    assert (
        "pip install" in install_and_test
        and "pytest" in install_and_test
        and "ruff check" in install_and_test
        and "ruff format --check" in install_and_test  # lines within 100: the formatter wraps code
    )
    ci = (ROOT / ".ci" / "run").read_text()
    assert install_and_test in ci, ".ci/run must run the README's test command verbatim"
    assert 'PIP_CONSTRAINT="$PWD/.ci/constraints.txt"' in ci, (
        ".ci/run must install CI's pinned versions"
    )
    # A fresh Debian machine has neither Chromium nor the libusb that Open3D links: the test line
    # installs them, then checks every library the dependencies link before a test trips on one.
    packages = re.search(r"apt-get install -y ([\w.+ -]+?) &&", install_and_test)
    assert packages and {"chromium", "libusb-1.0-0"} <= set(packages.group(1).split()), (
        install_and_test
    )
    assert (
        install_and_test.index("pip install")
        < install_and_test.index("python -m tcsm.bench.system_libraries")
        < install_and_test.index("pytest")
    )
    assert "\nexport TCSM_TESTS_MUST_RUN=1\n" in ci, (
        ".ci/run must make every test run (tests/needs.py)"
    )


def declared_requirements(extra: str) -> list[Requirement]:
    """The project's requirements with `extra`, the extras it names in turn followed."""
    project = PYPROJECT["project"]
    requirements = [Requirement(r) for r in project["dependencies"]]
    pending, seen = [extra], set()
    while pending:
        name = pending.pop()
        seen.add(name)
        for requirement in map(Requirement, project["optional-dependencies"][name]):
            if requirement.name == project["name"]:
                pending += sorted(requirement.extras - seen)
            else:
                requirements.append(requirement)
    return requirements


def test_ci_pins_every_test_requirement_within_the_declared_range():
    pins = {}
    for line in (ROOT / ".ci" / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, version = line.split("==")
            pins[canonicalize_name(name)] = version
    for requirement in declared_requirements("test"):
        name = canonicalize_name(requirement.name)
        assert name in pins, (
            f"{requirement.name} is required but .ci/constraints.txt does not pin it"
        )
        assert requirement.specifier.contains(pins[name], prereleases=True), (
            f".ci/constraints.txt pins {requirement.name}=={pins[name]}, outside pyproject's "
            f"{requirement}"
        )


def test_the_console_script_dispatches_to_subcommands():
    result = subprocess.run(["tcsm", "--help"], capture_output=True, text=True, check=False)
    assert result.returncode == 0
    for name in cli_commands():
        assert name in result.stdout
    unknown = subprocess.run(
        ["tcsm", "no-such-command"], capture_output=True, text=True, check=False
    )
    assert unknown.returncode == 2 and "invalid choice" in unknown.stderr


def test_the_apis_map_defaults_are_the_maps_defaults():
    import dataclasses

    from tcsm.schemas.api import MapCreate
    from tcsm.server.map_types import MapSettings

    created = MapCreate(id="x")
    for field in dataclasses.fields(MapSettings):
        assert getattr(created, field.name) == field.default, field.name


AGENT_LAYERS = ("sim", "nav", "eval")  # tcsm.agent's subpackages: each imports only those before it


def agent_imports(path: Path, package: str):
    """Every module `path` (a module of `package`) imports, inside functions too, relative imports
    resolved, and `from X import Y` as X.Y as well (Y may be a module)."""
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            parts = package.split(".")
            base = parts[: len(parts) - node.level + 1] if node.level else []
            module = ".".join([*base, node.module] if node.module else base)
            yield module
            yield from (f"{module}.{alias.name}" for alias in node.names)


def test_inside_the_agent_the_simulator_comes_before_the_navigator_before_the_evaluation():
    # docs/ARCHITECTURE.md "Layout": tcsm.agent.sim <- tcsm.agent.nav <- tcsm.agent.eval. An import
    # inside a function counts: deferring an import hides a loop, it does not remove one.
    for rank, layer in enumerate(AGENT_LAYERS):
        later = [f"tcsm.agent.{name}" for name in AGENT_LAYERS[rank + 1 :]]
        paths = python_files(f"agent/{layer}")
        assert paths, f"agent/{layer} has no modules"
        for path in paths:
            folder, *subfolders = path.parent.relative_to(ROOT).parts
            package = ".".join((FOLDERS[folder], *subfolders))
            for module in agent_imports(path, package):
                for other in later:
                    assert module != other and not module.startswith(other + "."), (
                        f"{path.relative_to(ROOT)} imports {module}: tcsm.agent.{layer} comes "
                        f"before {other}"
                    )
