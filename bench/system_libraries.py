"""Find the system libraries that tcsm's installed dependencies link and this machine lacks.

A wheel's compiled modules link some libraries from the system rather than shipping them (Open3D
links libusb-1.0.so.0, OpenCV libGL on some builds). On a machine without one, the failure comes
late and far from its cause: an ImportError in whichever test imports the module first. This check
finds every one up front. For each ELF file (extension module, shared library, bundled executable
such as Playwright's driver) of the distributions that `tcsm[EXTRA]` requires, as installed, `ldd`
lists what it links; a library that does not resolve, and that no installed distribution ships
itself, is missing from the system. Each is named with the Debian package that provides it, and the
exit status is 1, so CI stops here, naming it, before any test runs.

    python -m tcsm.bench.system_libraries                      # tcsm[test]'s closure python -m
    tcsm.bench.system_libraries --command chromium   # and a program the tests run python -m
    tcsm.bench.system_libraries --list               # every system library, and its package

`.ci/run` runs it after installing, before the tests. `missing_library_hint` turns an ImportError
that names a missing library into the install line (`tcsm bench --peers` uses it)."""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from importlib import metadata
from pathlib import Path

# Files that cannot be ELF objects: not read at all (a closure holds tens of thousands of them).
NOT_ELF_SUFFIXES = {
    ".py",
    ".pyc",
    ".pyi",
    ".pyx",
    ".pxd",
    ".txt",
    ".md",
    ".rst",
    ".json",
    ".js",
    ".mjs",
    ".ts",
    ".map",
    ".html",
    ".css",
    ".svg",
    ".png",
    ".jpg",
    ".h",
    ".hpp",
    ".c",
    ".cpp",
    ".toml",
    ".cfg",
    ".ini",
    ".yaml",
    ".yml",
    ".csv",
    ".npy",
    ".npz",
    ".typed",
    ".pem",
}
# Debian's package for the libraries seen missing on fresh machines, where the policy name (below)
# is not the package's name or is worth stating. Checked with apt-cache when its lists are there.
KNOWN_PACKAGES = {
    "libusb-1.0.so.0": "libusb-1.0-0",  # Open3D
    "libglib-2.0.so.0": "libglib2.0-0",  # OpenCV (non-headless builds), Chromium
    "libgthread-2.0.so.0": "libglib2.0-0",
    "libgobject-2.0.so.0": "libglib2.0-0",
    "libGL.so.1": "libgl1",  # Open3D's GUI module, OpenCV
    "libEGL.so.1": "libegl1",
    "libgomp.so.1": "libgomp1",  # OpenMP (Open3D, scikit builds)
    "libX11.so.6": "libx11-6",
    "libxcb.so.1": "libxcb1",
    "libtbb.so.12": "libtbb12",  # numba's TBB threading layer
}
# Compiled files that load only beside another framework the user installs, and link its libraries
# (which come from that framework's wheels, never from the system): not checked.
OPTIONAL_PLUGINS = {
    "open3d_torch_ops.so": "Open3D's PyTorch ops, loaded by open3d.ml.torch only, beside PyTorch",
    "open3d_tf_ops.so": "Open3D's TensorFlow ops, loaded by open3d.ml.tf only, beside TensorFlow",
}
LDD_LINE = re.compile(r"^\s*(\S+)\s+=>\s+(not found|\S+)")


def requirement_closure(root: str) -> dict[str, metadata.Distribution]:
    """The installed distributions `root` (e.g. "tcsm[test]") requires, itself included, by name."""
    # packaging (the bench extra's) evaluates requirement markers exactly as pip does.
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    found: dict[str, metadata.Distribution] = {}
    pending = [Requirement(root)]
    expanded: set[tuple[str, frozenset[str]]] = set()
    while pending:
        requirement = pending.pop()
        name = canonicalize_name(requirement.name)
        if (name, frozenset(requirement.extras)) in expanded:
            continue
        expanded.add((name, frozenset(requirement.extras)))
        try:
            distribution = found.get(name) or metadata.distribution(requirement.name)
        except metadata.PackageNotFoundError:
            continue  # not installed: pip said so already, and no file of it can lack a library
        found[name] = distribution
        for text in distribution.requires or []:
            needed = Requirement(text)
            environments = [{"extra": extra} for extra in requirement.extras] or [{"extra": ""}]
            if needed.marker is None or any(needed.marker.evaluate(env) for env in environments):
                pending.append(needed)
    return found


def elf_files(distribution: metadata.Distribution) -> list[Path]:
    files = []
    for relative in distribution.files or []:
        if relative.suffix in NOT_ELF_SUFFIXES or relative.name in OPTIONAL_PLUGINS:
            continue
        path = Path(distribution.locate_file(relative))
        try:
            with path.open("rb") as file:
                if file.read(4) == b"\x7fELF":
                    files.append(path)
        except OSError:
            continue
    return files


def linked_libraries(path: Path) -> dict[str, str | None]:
    """What `ldd` says `path` links: soname -> resolved path, or None where it does not resolve."""
    result = subprocess.run(
        ["ldd", str(path)], capture_output=True, text=True, check=False, timeout=60
    )
    libraries = {}
    for line in result.stdout.splitlines():
        match = LDD_LINE.match(line)
        if match:
            libraries[match.group(1)] = None if match.group(2) == "not found" else match.group(2)
    return libraries


def policy_name(soname: str) -> str | None:
    """Debian's name for the package of a shared library (policy 8.1): libfoo.so.N is libfooN,
    libfoo2.so.N (the name ending in a digit) is libfoo2-N, lowercase."""
    match = re.fullmatch(r"(lib.+?)\.so(?:\.(\d+))?(?:\.[\d.]+)?", soname)
    if not match:
        return None
    name, version = match.group(1).lower(), match.group(2) or ""
    return f"{name}-{version}" if version and name[-1].isdigit() else name + version


def apt_candidate(package: str) -> bool:
    """Whether apt can install `package` here (False also when apt's lists were never fetched)."""
    if shutil.which("apt-cache") is None:
        return False
    result = subprocess.run(
        ["apt-cache", "policy", package], capture_output=True, text=True, check=False
    )
    candidate = re.search(r"Candidate:\s*(\S+)", result.stdout)
    return bool(candidate) and candidate.group(1) != "(none)"


def debian_package(soname: str) -> tuple[str, str]:
    """The Debian package that provides `soname`, and how that was found."""
    if shutil.which("apt-file"):
        result = subprocess.run(
            ["apt-file", "search", "--package-only", "--regexp", f"/{re.escape(soname)}$"],
            capture_output=True,
            text=True,
            check=False,
        )
        packages = result.stdout.split()
        if packages:
            return packages[0], "apt-file"
    names = [name for name in (KNOWN_PACKAGES.get(soname), policy_name(soname)) if name]
    # Debian 13 renamed libraries whose ABI moved to a 64-bit time_t: libfoo1 became libfoo1t64.
    for candidate in [variant for name in names for variant in (name, name + "t64")]:
        if apt_candidate(candidate):
            return candidate, "apt-cache"
    if names:
        return names[0], f"from its name; `apt-file search {soname}` confirms"
    return "?", f"`apt-file search {soname}` finds it"


def missing_library_hint(error: BaseException) -> str | None:
    """For an ImportError like "libusb-1.0.so.0: cannot open shared object file", what to
    install."""
    match = re.search(r"(lib[\w.+-]+\.so[\w.]*): cannot open shared object file", str(error))
    if not match:
        return None
    package, _ = debian_package(match.group(1))
    return (
        f"the system library {match.group(1)} is missing; on Debian/Ubuntu: apt-get install -y "
        f"{package}"
        if package != "?"
        else f"the system library {match.group(1)} is missing"
    )


def owning_package(path: str) -> str:
    """The installed Debian package that holds `path` (dpkg knows /usr/lib where ldd says /lib)."""
    candidates = {path, str(Path(path).resolve())}
    candidates |= {"/usr" + c for c in candidates if not c.startswith("/usr/")}
    for candidate in sorted(candidates):
        result = subprocess.run(
            ["dpkg", "-S", candidate], capture_output=True, text=True, check=False
        )
        if result.returncode == 0 and result.stdout:
            return result.stdout.split(":")[0]
    return "(no package)"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--requirement",
        default="tcsm[test]",
        metavar="REQ",
        help="the installed requirement whose closure is checked (default: tcsm[test])",
    )
    parser.add_argument(
        "--command",
        action="append",
        default=[],
        metavar="NAME",
        help="a program the tests run (e.g. chromium): it must exist and its libraries resolve",
    )
    parser.add_argument(
        "--list", action="store_true", help="also print every system library linked and its package"
    )
    args = parser.parse_args(argv)
    if shutil.which("ldd") is None:
        print("system_libraries: ldd is missing (Debian package libc-bin)", file=sys.stderr)
        return 2
    closure = requirement_closure(args.requirement)
    if not closure:
        print(
            f"system_libraries: {args.requirement} is not installed here (pip install it first)",
            file=sys.stderr,
        )
        return 2
    owners: dict[Path, str] = {}
    # every file name the closure ships: a library it bundles is not the system's
    shipped: set[str] = set()
    for distribution in closure.values():
        label = f"{distribution.metadata['Name']} {distribution.version}"
        for relative in distribution.files or []:
            shipped.add(relative.name)
        for path in elf_files(distribution):
            owners[path] = label
    problems = []
    for name in args.command:
        program = shutil.which(name)
        if program is None:
            problems.append(f"  the program {name} is missing (Debian package {name})")
            continue
        owners[Path(program).resolve()] = f"the program {name}"
    with ThreadPoolExecutor(max_workers=4) as pool:
        linked = dict(zip(owners, pool.map(linked_libraries, owners), strict=True))
    missing: dict[str, list[Path]] = defaultdict(list)
    system: dict[str, str] = {}
    for path, libraries in linked.items():
        for soname, resolved in libraries.items():
            if resolved is None and soname not in shipped:
                missing[soname].append(path)
            elif resolved is not None and "site-packages" not in resolved:
                system[soname] = resolved
    if args.list:
        print(f"system libraries linked by {args.requirement}'s compiled files:")
        for soname, resolved in sorted(system.items()):
            print(f"  {soname:32} {owning_package(resolved)}")
    packages = []
    for soname, paths in sorted(missing.items()):
        package, how = debian_package(soname)
        packages.append(package)
        users = sorted({owners[p] for p in paths})
        problems.append(
            f"  {soname}: Debian package {package} ({how}); linked by {len(paths)} file(s) of "
            f"{', '.join(users)}, e.g. {paths[0]}"
        )
    print(
        f"system_libraries: {len(owners)} compiled files of {len(closure)} distributions "
        f"({args.requirement}) checked with ldd"
    )
    if not problems:
        print("system_libraries: every library they link resolves")
        return 0
    print("system_libraries: this machine lacks what they need:", file=sys.stderr)
    print("\n".join(problems), file=sys.stderr)
    wanted = sorted(set(packages) | {name for name in args.command if shutil.which(name) is None})
    if wanted and "?" not in wanted:
        print(
            f"On Debian/Ubuntu: apt-get update && apt-get install -y {' '.join(wanted)}",
            file=sys.stderr,
        )
    return 1


if __name__ == "__main__":
    sys.exit(main())
