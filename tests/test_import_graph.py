"""No import loops in tcsm: the module graph of every package has no cycle.

The graph has one node per module of the packages pyproject.toml's `package-dir` maps (folder
`server` = `tcsm.server`, `server/store/writer.py` = `tcsm.server.store.writer`) and one edge per
import statement anywhere in a file (`ast.walk`: imports inside functions and under
`if TYPE_CHECKING:` count too, since a function-level import that closes a loop is still a loop,
only deferred; relative imports are resolved). `import P.m` is an edge to `P.m`; `from P import
name` is an edge to `P.name` when that is a module, else to `P`.

Importing a submodule is not an edge to its parent package's `__init__`. Python does run the
parent's `__init__` first, but a package whose `__init__` re-exports its own submodules
(`tcsm.client` re-exporting `MapClient` from `tcsm.client.map_client`) would otherwise be a loop
with each of them, which it is not: the `__init__` imports the submodule, the submodule never
needs the `__init__`. What that rule cannot see (an `__init__` that imports, through other
packages, a module that imports one of its submodules) is what
`test_every_client_module_imports_first_in_a_fresh_interpreter` catches by running the imports
(and `test_first_imports_find_an_init_that_reaches_back_into_its_importer` shows it does).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PACKAGE_DIR = PYPROJECT["tool"]["setuptools"]["package-dir"]


def module_files(package_dir: dict[str, str], root: Path) -> dict[str, Path]:
    """Module name -> its file, for every .py under each package's folder."""
    modules = {}
    for package, folder in package_dir.items():
        for path in sorted((root / folder).rglob("*.py")):
            parts = path.relative_to(root / folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join((package, *parts))] = path
    return modules


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules of `modules` that `module` (at `path`) imports, by the rule above."""
    is_package = path.name == "__init__.py"
    found = set()

    def nearest_module(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(nearest_module(alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                # `from . import x` in a package's __init__ is relative to the package itself
                base = module if is_package else module.rpartition(".")[0]
                for _ in range(node.level - 1):
                    base = base.rpartition(".")[0]
                source = f"{base}.{node.module}" if node.module else base
            else:
                source = node.module
            for alias in node.names:
                submodule = f"{source}.{alias.name}"
                found.add(submodule if submodule in modules else nearest_module(source))
    found.discard(None)
    found.discard(module)
    return found


def import_graph(package_dir: dict[str, str], root: Path) -> dict[str, set[str]]:
    modules = module_files(package_dir, root)
    return {module: imports_of(module, path, modules) for module, path in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm), each
    sorted, in sorted order."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph.get(node, ())):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(components)


def test_no_module_of_tcsm_imports_one_that_imports_it_back():
    graph = import_graph(PACKAGE_DIR, ROOT)
    assert len(graph) > 50 and "tcsm.client.recordings.base" in graph
    found = cycles(graph)
    assert not found, "import loops (each a set of modules that import each other):\n" + "\n".join(
        "  " + ", ".join(component) for component in found
    )


def test_the_detector_finds_a_loop_and_spares_a_re_exporting_init(tmp_path):
    # so the test above cannot pass for a detector that finds nothing
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("from toy.a import A\n")  # re-exports: not a loop
    (package / "a.py").write_text("A = 1\n\ndef later():\n    from toy.sub import b\n")
    (package / "sub" / "__init__.py").write_text("")
    (package / "sub" / "b.py").write_text("from ..c import C\n")  # relative, resolved
    (package / "c.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from toy import a\nC = 2\n"
    )
    (package / "d.py").write_text("import toy.c\nfrom toy import A\n")  # outside the loop
    graph = import_graph({"toy": "pkg"}, tmp_path)
    assert graph["toy"] == {"toy.a"}
    assert graph["toy.sub.b"] == {"toy.c"}
    assert graph["toy.d"] == {"toy.c", "toy"}  # A is a name of toy's __init__, not a module
    assert cycles(graph) == [["toy.a", "toy.c", "toy.sub.b"]]
    (package / "c.py").write_text("C = 2\n")
    assert cycles(import_graph({"toy": "pkg"}, tmp_path)) == []


CLIENT_MODULES = sorted(m for m in module_files(PACKAGE_DIR, ROOT) if m.startswith("tcsm.client"))
# Imports each module first, in one interpreter: every module of the package (argv[2]) is
# forgotten before the next, so each one is the first of it imported (numpy and the rest stay
# loaded: they are not ours).
FIRST_IMPORTS = """
import importlib, json, sys
names, top = json.loads(sys.argv[1]), sys.argv[2]
failures = {}
for name in names:
    for loaded in [m for m in sys.modules if m == top or m.startswith(top + ".")]:
        del sys.modules[loaded]
    try:
        importlib.import_module(name)
    except Exception as error:
        failures[name] = f"{type(error).__name__}: {error}"
print(json.dumps(failures))
"""


def first_import_failures(modules: list[str], top: str, path: Path = ROOT) -> dict[str, str]:
    result = subprocess.run(
        [sys.executable, "-c", FIRST_IMPORTS, json.dumps(modules), top],
        capture_output=True,
        text=True,
        check=True,
        cwd=path,
    )
    return json.loads(result.stdout.splitlines()[-1])


def test_every_client_module_imports_first_in_a_fresh_interpreter():
    assert first_import_failures(CLIENT_MODULES, "tcsm") == {}


def test_first_imports_find_an_init_that_reaches_back_into_its_importer(tmp_path):
    # The trap the graph's rule spares: rec/__init__ imports rec.reader, which imports ros.m,
    # which imports rec.base; importing ros.m first runs rec/__init__ while ros.m is half-built.
    (tmp_path / "trap" / "rec").mkdir(parents=True)
    (tmp_path / "trap" / "ros").mkdir()
    for init in ("trap", "trap/ros"):
        (tmp_path / init / "__init__.py").write_text("")
    (tmp_path / "trap" / "rec" / "__init__.py").write_text("from trap.rec.reader import R\n")
    (tmp_path / "trap" / "rec" / "base.py").write_text("B = 1\n")
    (tmp_path / "trap" / "rec" / "reader.py").write_text("from trap.ros.m import M\nR = M\n")
    (tmp_path / "trap" / "ros" / "m.py").write_text("from trap.rec.base import B\nM = B\n")
    assert cycles(import_graph({"trap": "trap"}, tmp_path)) == []
    failures = first_import_failures(["trap.rec", "trap.ros.m"], "trap", tmp_path)
    assert list(failures) == ["trap.ros.m"] and "partially initialized" in failures["trap.ros.m"]


def test_the_recordings_and_ingest_import_no_ros_library():
    # rosbags and OpenCV are the `ros` extra: a folder recording must be read without them
    probe = (
        "import sys, tcsm.client.recordings, tcsm.client.ingest, tcsm.client.ros.messages; "
        "print(sorted(m for m in ('rosbags', 'cv2') if m in sys.modules))"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert result.stdout.split() == ["[]"]
