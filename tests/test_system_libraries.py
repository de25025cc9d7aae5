"""`python -m tcsm.bench.system_libraries`, the check CI runs before the tests: real ELF libraries
built here with the C compiler, linked against libraries then removed, in a distribution installed
on a path of its own, and the check's verdict on them read from its output."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import needs
import pytest

from tcsm.bench.system_libraries import debian_package, missing_library_hint, policy_name


def compile_library(folder: Path, soname: str, *, links: list[Path] = ()) -> Path:
    """A shared library named `soname` (its file and SONAME), linking the libraries `links`."""
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        needs.missing(
            "no C compiler (cc) to build test libraries (on Debian/Ubuntu: apt-get install -y gcc)"
        )
    source = folder / f"{soname}.c"
    source.write_text(f"int tcsm_test_{abs(hash(soname))}(void) {{ return 7; }}\n")
    output = folder / soname
    command = [
        compiler,
        "-shared",
        "-fPIC",
        f"-Wl,-soname,{soname}",
        "-o",
        str(output),
        str(source),
    ]
    # --no-as-needed: the test functions call nothing, and a linker that drops unused libraries
    # (as-needed is the default on Ubuntu) would leave the links out.
    command += (
        ["-Wl,--no-as-needed"]
        + [f"-L{lib.parent}" for lib in links]
        + [f"-l:{lib.name}" for lib in links]
    )
    subprocess.run(command, check=True, capture_output=True, timeout=60)
    return output


def install_distribution(
    site: Path, name: str, files: dict[str, Path], requires: list[str] = ()
) -> None:
    """A distribution in `site` as pip leaves one: its files and a dist-info with METADATA and
    RECORD."""
    info = site / f"{name}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: "
        + name
        + "\nVersion: 1.0\n"
        + "".join(f"Requires-Dist: {r}\n" for r in requires)
    )
    for relative, source in files.items():
        (site / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(source, site / relative)
    (info / "RECORD").write_text(
        "".join(f"{relative},,\n" for relative in [*files, f"{info.name}/METADATA"])
    )


def check(site: Path, requirement: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tcsm.bench.system_libraries", "--requirement", requirement],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env={**os.environ, "PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"},
    )


@pytest.fixture
def site(tmp_path) -> Path:
    """Two distributions: `fakecv` (an extension linking a system library no machine has, named
    as Debian names libraries, and one it bundles) and `fakeml`, required by fakecv's `ml` extra
    only, whose extension links another missing library."""
    build, site = tmp_path / "build", tmp_path / "site"
    build.mkdir()
    system = compile_library(build, "libtcsm-absent-1.0.so.0")
    absent = compile_library(build, "libtcsmabsent7.so.3")
    bundled = compile_library(build, "libfakecv_bundled.so.1")
    extension = compile_library(
        build, "_core.cpython-311-x86_64-linux-gnu.so", links=[system, bundled]
    )
    ml_extension = compile_library(build, "_ml.cpython-311-x86_64-linux-gnu.so", links=[absent])
    install_distribution(
        site,
        "fakecv",
        {"fakecv/_core.so": extension, "fakecv.libs/libfakecv_bundled.so.1": bundled},
        requires=['fakeml; extra == "ml"', "numpy"],
    )
    install_distribution(site, "fakeml", {"fakeml/_ml.so": ml_extension})
    for library in (system, absent, bundled):
        library.unlink()  # gone from the machine, as on a fresh one
    return site


def test_a_library_an_extension_links_and_the_machine_lacks_is_named_with_its_debian_package(site):
    result = check(site, "fakecv")
    assert result.returncode == 1, result.stdout + result.stderr
    assert "libtcsm-absent-1.0.so.0: Debian package libtcsm-absent-1.0-0" in result.stderr
    assert "fakecv 1.0" in result.stderr and "fakecv/_core.so" in result.stderr
    assert "apt-get install -y libtcsm-absent-1.0-0" in result.stderr
    # The library the distribution ships itself is not the system's to provide; numpy's are all
    # there.
    assert "libfakecv_bundled" not in result.stderr and "numpy" not in result.stderr
    assert "libtcsmabsent7" not in result.stderr  # fakeml is required by the ml extra only


def test_an_extras_requirements_are_checked_too(site):
    result = check(site, "fakecv[ml]")
    assert result.returncode == 1
    assert (
        "libtcsmabsent7.so.3: Debian package libtcsmabsent7-3" in result.stderr
        and "fakeml 1.0" in result.stderr
    )
    assert "libtcsm-absent-1.0.so.0" in result.stderr


def test_a_closure_whose_libraries_all_resolve_passes(tmp_path):
    build, site = tmp_path / "build", tmp_path / "site"
    build.mkdir()
    library = compile_library(build, "libtcsmpresent.so.1")
    extension = compile_library(build, "_ok.so", links=[library])
    install_distribution(
        site, "fakeok", {"fakeok/_ok.so": extension, "fakeok/libtcsmpresent.so.1": library}
    )
    result = subprocess.run(
        ["ldd", str(site / "fakeok/_ok.so")], capture_output=True, text=True, check=False
    )
    assert "libtcsmpresent.so.1 => not found" in result.stdout  # no rpath: ldd alone cannot find it
    passed = check(site, "fakeok")
    assert passed.returncode == 0, passed.stderr
    assert (
        "2 compiled files of 1 distributions" in passed.stdout
        and "every library they link resolves" in passed.stdout
    )
    missing = check(site, "not-installed-anywhere")
    assert (
        missing.returncode == 2 and "not-installed-anywhere is not installed here" in missing.stderr
    )


def test_debian_package_names_follow_the_library_naming_policy():
    assert policy_name("libusb-1.0.so.0") == "libusb-1.0-0"
    assert policy_name("libGL.so.1") == "libgl1"
    assert policy_name("libX11.so.6") == "libx11-6"
    assert policy_name("libgomp.so.1.0.0") == "libgomp1"
    assert policy_name("libnss3.so") == "libnss3"
    # where the policy name is not it
    assert debian_package("libglib-2.0.so.0")[0].startswith("libglib2.0-0")
    hint = missing_library_hint(
        ImportError("libusb-1.0.so.0: cannot open shared object file: No such file")
    )
    assert (
        hint
        == "the system library libusb-1.0.so.0 is missing; on Debian/Ubuntu: apt-get install -y "
        "libusb-1.0-0"
    )
    assert missing_library_hint(ImportError("No module named 'open3d'")) is None
