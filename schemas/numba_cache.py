"""Where numba caches the compiled kernels (`cache=True`): beside their source (`__pycache__`), in
the user's cache folder, or, when neither can be written, a private temporary folder, with one
warning.

Without a writable place numba refuses to compile a cached function at all ("cannot cache
function ...: no locator available"), at import: a package installed by root and run by a
service user without a home (a systemd unit, a container's non-root user) could not start. Each
module that compiles with `cache=True` calls `ensure_cache(__file__)` before its first decorator.
A folder chosen by the user (`NUMBA_CACHE_DIR`) is always kept.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

log = logging.getLogger("tcsm")


def _writable(folder: Path) -> bool:
    """What numba's locators ask of a cache folder: it can be made and written."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError:
        return False
    return True


def ensure_cache(source_file: str) -> Path | None:
    """Make sure numba can cache the functions of `source_file`; the folder it was given, if it
    had to be given one (None: numba's own places will do)."""
    import numba
    from numba.misc.appdirs import AppDirs

    if numba.config.CACHE_DIR:
        return None
    if _writable(Path(source_file).parent / "__pycache__"):
        return None
    if _writable(Path(AppDirs(appname="numba", appauthor=False).user_cache_dir)):
        return None
    folder = Path(tempfile.mkdtemp(prefix="tcsm-numba-cache-"))
    numba.config.CACHE_DIR = str(folder)
    log.warning(
        "numba can write neither beside %s nor in this user's cache folder: the compiled kernels "
        "are "
        "cached in %s for this process only (every start compiles them again, about a minute); set "
        "NUMBA_CACHE_DIR to a folder this user can write to keep them",
        Path(source_file).parent,
        folder,
    )
    return folder
