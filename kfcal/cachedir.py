"""Where numba keeps the compiled kernels: beside the code when the package folders are writable, else
a per-user cache folder (a read-only install still compiles only once).  Run by ``import kfcal``, before
numba is first imported (numba reads NUMBA_CACHE_DIR then)."""
from __future__ import annotations

import os
import sys
from importlib.util import find_spec

CACHE_ENV = "NUMBA_CACHE_DIR"  # numba's variable for where compiled kernels are kept; a user's own is respected


def _user_cache_home() -> str | None:
    """The platform's per-user cache folder (XDG on Linux), or None without a home."""
    if sys.platform == "win32":
        return os.environ.get("LOCALAPPDATA")
    if sys.platform == "darwin":
        home = os.path.expanduser("~")
        return os.path.join(home, "Library", "Caches") if home != "~" else None
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and os.path.isabs(xdg):
        return xdg
    home = os.path.expanduser("~")
    return os.path.join(home, ".cache") if home != "~" else None


def _writable(path: str) -> bool:
    """Can this process write there (numba keeps its cache in ``__pycache__`` beside a module)?"""
    pyc = os.path.join(path, "__pycache__")
    return os.access(pyc if os.path.isdir(pyc) else path, os.W_OK)


def _private_dir(path: str) -> bool:
    """Make ``path`` (mode 700) or check it is this user's own, not a link, and not writable by others:
    numba's cache files are pickles, so a folder someone else can write to must not be used."""
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return False
    own = not hasattr(os, "getuid") or st.st_uid == os.getuid()
    return own and not os.path.islink(path) and not st.st_mode & 0o022 and os.access(path, os.W_OK)


def package_dirs(subs=("kfcal.models", "kfcal.sequences")) -> list[str]:
    """The folders of kfcal's modules (by default those with kernels): kfcal.models and kfcal.sequences
    are subfolders once installed, beside kfcal/ in a source tree (package-dir)."""
    dirs = [os.path.dirname(os.path.abspath(__file__))]  # kfcal/
    for sub in subs:
        spec = find_spec(sub)
        dirs += list(spec.submodule_search_locations or []) if spec else []
    return dirs


def tree_writable(dirs=None) -> bool:
    """Can this process write kfcal's ``__pycache__`` folders (a source tree, an install of the user's own)?"""
    return all(_writable(d) for d in (package_dirs() if dirs is None else dirs))


def kernel_cache_dir() -> str | None:
    """Where the compiled kernels are kept: None for numba's default, beside the code (the package
    folders are writable: a source tree, an install of the user's own); else a per-user folder
    (``~/.cache/kfcal/numba`` on Linux), else a private folder in the temporary directory."""
    if os.environ.get(CACHE_ENV):
        return os.environ[CACHE_ENV]
    if tree_writable():
        return None
    base = _user_cache_home()
    if base and _private_dir(os.path.join(base, "kfcal", "numba")):
        return os.path.join(base, "kfcal", "numba")
    import tempfile  # only without a usable per-user folder (import kfcal does without it)

    uid = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    tmp = os.path.join(tempfile.gettempdir(), f"kfcal-numba-{uid}")
    return tmp if _private_dir(tmp) else tempfile.mkdtemp(prefix="kfcal-numba-")


def kernels_folder() -> str:
    """Where the kernels are: numba's cache folder, or (numba's default, beside the code) kfcal's
    ``__pycache__``.  The kernels built ahead of time (:mod:`kfcal.aot`) and the stamp of a first run's
    compile (:mod:`kfcal.kernels`) sit there."""
    return kernel_cache_dir() or os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__")


def set_kernel_cache() -> None:
    """numba reads NUMBA_CACHE_DIR when it is first imported: set it before (every kernel module is
    under kfcal, so this runs first); the environment also carries it to helper processes."""
    path = kernel_cache_dir()
    if path is None or os.environ.get(CACHE_ENV):
        return
    os.environ[CACHE_ENV] = path
    if "numba" in sys.modules:  # imported before kfcal: its configuration is read already
        sys.modules["numba"].config.CACHE_DIR = path
