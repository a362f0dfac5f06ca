"""The kernels built ahead of time: one extension module that later runs load without numba.

numba's start (its import and typing registries, 0.4-0.5 s) was a third of a warm run.  After a
run that had to start numba, kfcal builds every kernel (:data:`kfcal.models.jit.KERNELS`) into one
extension module with numba's ``pycc`` in a background process (:func:`spawn_build`, about 15 s of
one core, at low priority), beside the kernels' cache (:func:`kfcal.cachedir.kernels_folder`).  A
manifest there records what the module was built from (Python, numpy, and the size and time of
every kfcal module the kernels' modules import); :func:`select`, run by ``import kfcal``, loads the
module only while all of that is unchanged: an edit or an upgrade falls back to numba (whose own
cache still holds the kernels) and the next run builds the module again.

The build needs a C compiler and Python's headers (as any extension module); without them it fails
once, leaves the reason in ``kfcal-aot-*.failed`` and runs keep numba's kernels.  ``KFCAL_AOT=0``
turns the module off (neither loaded nor built), as does ``NUMBA_DISABLE_JIT=1``.

``import kfcal`` runs this module (:func:`select`) and stays light (no numpy, no numba): what only a
build needs is imported where the build does it.
"""
from __future__ import annotations

import json
import os
import sys
import time
import zlib

from kfcal.models import jit

from .cachedir import kernels_folder

ENV = "KFCAL_AOT"
LOCK = "kfcal-aot.lock"
BUILD_S = 15.0  # wall seconds of a build on the bench machine (one core), for the line that says so
FORMAT = 1  # the manifest's layout


def _key() -> str:
    """This environment's (Python prefix and kfcal's folder): environments sharing a cache folder (a
    per-user one) keep a manifest each instead of rebuilding over each other's."""
    here = os.path.dirname(os.path.abspath(__file__))
    return f"{zlib.crc32(f'{sys.prefix}|{here}'.encode()):08x}"


def manifest_name() -> str:
    return f"kfcal-aot-{_key()}.json"


def failed_name() -> str:
    return f"kfcal-aot-{_key()}.failed"


def enabled() -> bool:
    return os.environ.get(ENV, "1") != "0" and os.environ.get("NUMBA_DISABLE_JIT", "0") == "0"


def _stat(path: str) -> list:
    st = os.stat(path)
    return [st.st_mtime_ns, st.st_size]


def _sources() -> dict:
    """What the built module depends on, from this process (the builder: kfcal and the kernels'
    modules imported, nothing else of kfcal): every kfcal module's file, and numpy's."""
    import numpy  # a build's (import kfcal does without numpy)

    files = {m.__file__ for name, m in sys.modules.items()
             if (name == "kfcal" or name.startswith("kfcal.")) and getattr(m, "__file__", None)}
    files.add(numpy.__file__)
    return {os.path.abspath(f): _stat(f) for f in sorted(files)}


def _read_manifest(d: str) -> dict | None:
    try:
        with open(os.path.join(d, manifest_name()), encoding="utf-8") as f:
            m = json.load(f)
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) and m.get("format") == FORMAT else None


def current(d: str | None = None) -> str | None:
    """The built module's path, if it was built from what is installed now (else None)."""
    d = d or kernels_folder()
    m = _read_manifest(d)
    if m is None or not _unchanged(m):
        return None
    path = os.path.join(d, str(m.get("module", "")))
    return path if os.path.isfile(path) else None


def select() -> None:
    """Run by ``import kfcal``, before any kernel module: load the kernels from the built module when
    it is current."""
    if enabled() and jit.AOT_PATH is None:
        jit.AOT_PATH = current()


def _unchanged(m: dict) -> bool:
    """Were these manifest's sources (Python, files) what is installed now?"""
    try:
        return (m.get("python") == sys.version and m.get("platform") == sys.platform
                and all(_stat(p) == v for p, v in m["files"].items()))
    except (OSError, KeyError, TypeError, AttributeError):
        return False


def failed(d: str | None = None) -> str | None:
    """Why the last build failed (None: it did not, or its sources changed since: an upgrade or an
    edit is worth another try; the same sources are not)."""
    try:
        with open(os.path.join(d or kernels_folder(), failed_name()), encoding="utf-8") as f:
            why, _, m = f.read().partition("\n")
        return why if _unchanged(json.loads(m)) else None
    except (OSError, ValueError, AttributeError):
        return None


def _numba_types(types: tuple):
    from numba import types as nt  # a build's

    elem = {"f8": nt.float64, "i8": nt.int64, "u1": nt.uint8}
    return tuple(elem[t] if ndim == 0 else nt.Array(elem[t], ndim, "C" if c else "A") for t, ndim, c in types)


def _release_gil() -> None:
    """pycc's wrappers hold the GIL; every kernel is ``nogil`` (the reader parses in threads), so the
    builder's pycc compiles with numba's flag for it, as numba's own wrappers of these kernels."""
    import numba.pycc.compiler as pc  # a build's

    if not all(k.opts.get("nogil") for k in jit.KERNELS):
        return

    class Flags(pc.Flags):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.release_gil = True

    pc.Flags = Flags


def build(d: str | None = None) -> str:
    """Build the module into ``d`` (default: :func:`kfcal.cachedir.kernels_folder`) and write its manifest;
    returns its path.  One build at a time per folder (a lock); another process's finished build is kept."""
    import fcntl  # a build's, as the two below (the module's note)
    import shutil
    import tempfile

    d = d or kernels_folder()
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, LOCK), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        from kfcal.sequences.writer import atomic_open  # a build's, as kernels below (numpy with it)

        from . import kernels

        if jit.aot_loaded():
            raise RuntimeError("this process loaded the built module: build with KFCAL_AOT=0")
        kernels.import_all()
        # the sources as compiled: stated now, so that an edit or an upgrade during the build leaves the
        # module stale (stated at its end, a module of the old sources passed for current)
        files = _sources()
        path = current(d)
        if path is not None:
            return path
        from numba.pycc import CC  # a build's, as every numba import here
        from numba.pycc.platform import external_compiler_works

        if not external_compiler_works():  # before the compiles: a missing compiler fails at once
            raise RuntimeError("no working C compiler (an extension module needs one, and Python's headers)")
        _release_gil()
        tmp = tempfile.mkdtemp(prefix="kfcal-aot-", dir=d)
        try:
            cc = CC(jit.AOT_NAME)
            cc.output_dir, cc.verbose = tmp, False
            cc.target_cpu = "host"
            for k in jit.KERNELS:
                disp = k.jit()
                args = _numba_types(k.types)
                disp.compile(args)  # numba's cache has it after a run: the return type, at once
                cc.export(jit.symbol(k.module, k.name), disp.overloads[args].signature.return_type(*args))(k.py_func)
            cc.compile()
            name = f"{jit.AOT_NAME}-{time.time_ns():x}{os.path.splitext(cc.output_file)[1]}"
            os.replace(os.path.join(tmp, cc.output_file), os.path.join(d, name))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        old = _read_manifest(d)
        with atomic_open(os.path.join(d, manifest_name())) as f:
            json.dump({"format": FORMAT, "module": name, "python": sys.version, "platform": sys.platform,
                       "files": files}, f, indent=1)
        if old and old.get("module") != name:  # the module it replaces (a process may have it loaded:
            try:  # on POSIX its file stays readable to that process)
                os.remove(os.path.join(d, str(old["module"])))
            except OSError:
                pass
        try:
            os.remove(os.path.join(d, failed_name()))
        except OSError:
            pass
        return os.path.join(d, name)


def _building(d: str) -> bool:
    """Is a build running for this folder (its lock held)?"""
    import fcntl  # asked only after a run that started numba (the module's note)

    try:
        with open(os.path.join(d, LOCK), "a") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return True
            fcntl.flock(lock, fcntl.LOCK_UN)
    except OSError:
        return False
    return False


def wanted() -> bool:
    """Should this run start a build: numba started here (its kernels were used), the module is on,
    not current, has not failed for these sources, and no build is running?"""
    if not enabled() or jit.aot_loaded() or "numba" not in sys.modules or sys.platform == "win32":
        return False
    d = kernels_folder()
    return current(d) is None and failed(d) is None and not _building(d)


def spawn_build():
    """Start the build in a background process of its own (it outlives this one); its Popen or None."""
    import subprocess  # a build's start (the module's note)

    try:
        return subprocess.Popen(builder_command(), stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                                env={**os.environ, ENV: "0"})  # the builder runs numba's kernels
    except OSError:
        return None


def wait_for(d: str | None = None, timeout_s: float = 600.0) -> str | None:
    """After a build was started: wait until its module is current (returns its path) or it failed,
    or ``timeout_s`` passed (None)."""
    d = d or kernels_folder()
    t_end = time.monotonic() + timeout_s
    while (path := current(d)) is None and failed(d) is None and time.monotonic() < t_end:
        time.sleep(0.1)
    return path


def builder_command() -> list:
    """The builder's command line (:func:`_main`)."""
    return [sys.executable, "-c", "import kfcal.aot as m, sys; sys.exit(m._main())"]


def _main() -> int:
    """The builder (:func:`spawn_build`): build, or record why it failed."""
    try:
        os.nice(10)  # a background job: the user's next run comes first
    except (AttributeError, OSError):
        pass
    d = kernels_folder()
    try:
        build(d)
    except Exception as e:  # recorded, not retried for these sources (see failed); an interrupt is not a failure
        from kfcal.sequences.writer import atomic_open  # numpy with it

        try:
            m = {"format": FORMAT, "python": sys.version, "platform": sys.platform, "files": _sources()}
            with atomic_open(os.path.join(d, failed_name())) as f:
                f.write(f"{type(e).__name__}: {e}".replace("\n", " ") + "\n" + json.dumps(m) + "\n")
        except OSError:
            pass
        return 1
    return 0


