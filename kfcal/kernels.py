"""The compiled (numba) kernels of a run, by stage: which are compiled already, and compiling them
ahead on a first run.

numba compiles a kernel the first time it is called and keeps it on disk (``cache=True``; where:
:func:`kfcal.kernel_cache_dir`), so only the first run after an install or an upgrade compiles,
and later runs load the kernels in a fraction of a second.  This module

- lists the kernels (the numba functions called from Python) of each stage of a run (:data:`STAGES`),
  with what each costs to compile, so that a first run can say what it is doing and for how long
  (:func:`start`, the line "compiling kernels, first run only, about N s");
- tells which are not in the cache, without compiling anything (:func:`missing`);
- compiles a run's later stages (propagation and updates) in a helper process on another core while
  this one reads the log and compiles the reader's kernels (:func:`start`, :func:`ready`): the
  helper writes them into the cache, and this process loads them from there when it needs them.  On
  what looks like a first run (no stamp of a compile beside the kernels, :func:`start_early`) the
  helper starts before this process imports numba; it also writes kfcal's bytecode
  (:func:`write_bytecode`);
- warms up given stages now (:func:`warm_up`: following a log, whose first update must not be late),
  by calls with the argument types of a run, so that exactly the signatures a run uses compile.

Every kernel compiles lazily on its first call as well: this module only makes that happen sooner
or beside; without it a run gives the same results.

A run imports this module before the heavy imports (:func:`start_early`: a first run's helper starts
before numpy and numba, 0.35 s): numpy, numba and kfcal's kernel modules are imported in the
functions that need them.
"""
from __future__ import annotations

import atexit
import importlib
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from importlib.util import find_spec

from kfcal.models import jit

from .cachedir import kernels_folder, package_dirs, tree_writable

COMPILE_START_S = 0.4  # numba's own start on its first compile in a process (typing registries), s
HELPER_START_S = 0.5  # a helper process's start beyond this one's (it starts before the heavy imports), s
HELPER_TIMEOUT_S = 120.0  # longest wait for the helper; then this process compiles what it still needs
USE_HELPER = True  # False: compile everything in this process (the bench's per-kernel costs)


@dataclass(frozen=True)
class Kernel:
    module: str  # where the numba function is (imported on demand)
    name: str
    compile_s: float  # CPU seconds to compile it and what it alone calls (`kfcal bench --kernels`, bench machine)


# In the order a run meets them.  The reader's and the detector's kernels (kfcal.sequences) are listed
# for the estimate and the follow warm-up; the compile times are those of `kfcal bench --kernels` on the
# bench machine (2-core Xeon VM), numba 0.68.
STAGES: dict[str, tuple[Kernel, ...]] = {
    "read": (Kernel("kfcal.sequences.csvfast", "_parse", 1.3),
             Kernel("kfcal.sequences.clean", "_scan", 0.45)),
    # no kernel has a slice assignment: numba 0.68 compiles its message for a shape mismatch (1.8 s) in
    # the first kernel that has one
    "detect": (Kernel("kfcal.sequences.spikes", "_flag", 0.45), Kernel("kfcal.sequences.static", "_still_runs", 0.4)),
    "propagate": (Kernel("kfcal.models.attitude", "_kernel", 1.1),),
    "blocks": (Kernel("kfcal.sequences.static", "block_sums", 0.4),),
    "update": (Kernel("kfcal.restupdate", "rest_update", 1.0), Kernel("kfcal.restupdate", "kalman_update", 0.55)),
}
RUN_STAGES = ("read", "detect", "propagate", "blocks", "update")  # a whole-file filter run
# compiled by the helper, in this order: not needed before the rests are found.  The rest blocks' sums
# (matching, the plan) are the helper's too: the two halves of a first run then take about as long
# (`kfcal bench --kernels`, 20:21: read and detect 3.3 s of CPU here, the helper's three 3.3 s)
AHEAD = ("propagate", "blocks", "update")


def announce(line: str) -> None:
    """The CLI's ``say`` for :func:`start`: standard error (standard output may be a JSON stream)."""
    print(line, file=sys.stderr, flush=True)


def import_all() -> None:
    """Import every module with kernels (their definitions: :data:`kfcal.models.jit.KERNELS`)."""
    for m in sorted({k.module for ks in STAGES.values() for k in ks}):
        importlib.import_module(m)


def _dispatcher(k: Kernel):
    return getattr(importlib.import_module(k.module), k.name)


def _jit_enabled() -> bool:
    import numba  # asked only where a kernel is numba's (a warm run never imports numba)

    return not numba.config.DISABLE_JIT


def is_cached(disp) -> bool | None:
    """Does numba's cache hold a compiled version of ``disp`` for this machine and this source (None:
    cannot tell, e.g. another numba version)?  Reads the cache's index only: nothing is compiled."""
    if disp.signatures:
        return True  # loaded or compiled in this process already
    try:  # numba's cache objects are not a public interface: any change there only means "cannot tell"
        cache = disp._cache
        index = cache._cache_file._load_index()
        codegen = disp.targetctx.codegen()
        return any(key == cache._index_key(key[0], codegen) for key in index)
    except Exception:
        return None


def missing(stages) -> list[Kernel]:
    """The kernels of these stages that a run surely calls and that are neither built ahead of time
    (:mod:`kfcal.aot`) nor in numba's cache (they would compile on their first call)."""
    disps = [(k, _dispatcher(k)) for s in stages for k in STAGES[s]]
    jitted = [(k, d) for k, d in disps if not hasattr(d, "definition")]  # a built kernel has its definition
    if not jitted or not _jit_enabled():
        return []
    return [k for k, d in jitted if is_cached(d) is False]


def estimate_s(here: list[Kernel], helper: list[Kernel]) -> float:
    """Wall seconds for compiling ``here`` in this process and ``helper`` beside it."""
    mine = COMPILE_START_S + sum(k.compile_s for k in here) if here else 0.0
    theirs = HELPER_START_S + COMPILE_START_S + sum(k.compile_s for k in helper) if helper else 0.0
    return max(mine, theirs)


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


class _Helper:
    """The helper process: it compiles its stages in order and prints each one's name when done."""

    def __init__(self, stages: tuple, early: bool = False):
        self.stages, self.early = stages, early  # early: started before it was known to be needed
        self.done = {s: threading.Event() for s in stages}
        self.proc = subprocess.Popen([sys.executable, "-m", "kfcal.kernels", *stages], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                     start_new_session=True)  # Ctrl-C is this process's to handle
        threading.Thread(target=self._listen, daemon=True).start()
        atexit.register(self.stop)

    def _listen(self) -> None:
        for line in self.proc.stdout:  # the helper's stages, one a line, as they are done
            if line.strip() in self.done:
                self.done[line.strip()].set()
        for e in self.done.values():  # it ended (or failed): what it did not do compiles here on first use
            e.set()

    def wait_for(self, stage: str) -> None:
        if not self.done[stage].wait(HELPER_TIMEOUT_S):
            self.stop()  # this process compiles what it still needs, as without a helper

    def stop(self, force: bool = False) -> None:
        """Stop it unless its kernels are done: then it is writing bytecode, which it finishes alone."""
        if self.proc.poll() is None and (force or not all(e.is_set() for e in self.done.values())):
            self.proc.terminate()  # numba writes its cache files whole (written aside, then renamed)
            self.proc.wait()


_helper: _Helper | None = None
_announced = False


# -- the stamp: a first run told apart before numba is imported -----------------------------------

STAMP_NAME = "kfcal-kernels.stamp"


def _stamp() -> str:
    """What the compiled kernels depend on, read without importing numba: Python, and the kernels'
    modules' and numba's files (an edit or an upgrade changes them)."""
    parts = [sys.version]
    for mod in sorted({k.module for ks in STAGES.values() for k in ks}) + ["numba"]:
        spec = find_spec(mod)
        st = os.stat(spec.origin) if spec is not None and spec.origin else None
        parts.append(f"{mod} {st.st_mtime_ns} {st.st_size}" if st else f"{mod} -")
    return "\n".join(parts) + "\n"


def _stamp_path() -> str:
    return os.path.join(kernels_folder(), STAMP_NAME)  # beside the kernels


def write_stamp() -> None:
    """After the helper compiled its stages: later runs are not first runs."""
    from kfcal.sequences.writer import atomic_open  # numpy with it (the module's note)

    path = _stamp_path()
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with atomic_open(path) as f:
            f.write(_stamp())
    except OSError:
        pass  # only the next run's early start is lost


def start_early(stages=RUN_STAGES, ahead=AHEAD) -> None:
    """Before the heavy imports of a run (numba, 0.35 s): on what looks like a first run (no stamp of
    these kernels' compile), start the helper on the ``ahead`` stages now rather than after them.
    :func:`start` then tells what is missing for sure (and stops the helper if nothing is)."""
    global _helper
    if (not USE_HELPER or _helper is not None or _cpus() < 2 or jit.AOT_PATH
            or os.environ.get("NUMBA_DISABLE_JIT", "0") != "0"):
        return
    try:
        with open(_stamp_path()) as f:
            if f.read() == _stamp():
                return
    except OSError:
        pass
    _helper = _Helper(tuple(s for s in ahead if s in stages), early=True)


def start(stages=RUN_STAGES, ahead=AHEAD, say=None) -> list[Kernel]:
    """At the start of a run: if kernels of ``stages`` are not compiled yet, say so once
    (``say(line)``) and compile those of the ``ahead`` stages in a helper process (given a second
    core; it may have started already, :func:`start_early`).  Returns the kernels that were missing.
    :func:`ready` waits for a stage of the helper's."""
    global _helper, _announced
    if _helper is not None and _helper.early and not missing(_helper.stages):  # nothing for it to compile
        _helper.stop(force=True)
        _helper = None
    todo = missing(stages)
    later = [k for s in ahead if s in stages for k in STAGES[s] if k in todo]
    if not todo:
        return []
    use_helper = USE_HELPER and bool(later) and _cpus() > 1
    here = [k for k in todo if not use_helper or k not in later]
    if say is not None and not _announced:
        n = estimate_s(here, later if use_helper else [])
        say(f"compiling kernels, first run only, about {max(1, round(n))} s")
        _announced = True
    if use_helper and _helper is None:
        _helper = _Helper(tuple(s for s in ahead if s in stages and any(k in later for k in STAGES[s])))
    return todo


def helper_stages() -> tuple:
    """The stages the helper compiles (none without one)."""
    return _helper.stages if _helper is not None else ()


def ready(stage: str) -> None:
    """Wait until the helper has compiled ``stage`` (at once if it does not compile it): from then on
    its kernels load from the cache."""
    if _helper is not None and stage in _helper.stages:
        _helper.wait_for(stage)


# -- warm-up calls: the argument types of a run (a log's arrays are views of one (N, 7) sample array) --
# each imports what it calls: numpy and the kernels' modules (the module's note)

def _log(n: int = 10):
    import numpy as np

    from kfcal.sequences.imulog import ImuLog
    from kfcal.sequences.samples import SampleBuffer

    buf = SampleBuffer(16)
    buf.add(np.arange(float(n)), np.zeros((n, 3)), np.zeros((n, 3)))
    t, g, a = buf.arrays()
    return ImuLog(t, 1.0, g, a)


def _warm_read():
    from kfcal.sequences.csvfast import parse_rows

    parse_rows(b"1,2,3,4,5,6,7\n")


def _warm_detect():
    import numpy as np

    from kfcal.sequences.spikes import repair_spikes
    from kfcal.sequences.static import _still_runs

    log = _log()
    _still_runs(log.dtheta, log.dvel, 1.0, 2, np.zeros(3), 1.0, 1.0)
    repair_spikes(log, 0, 10, (np.ones(3), np.ones(3)))


def _warm_blocks():
    import numpy as np

    from kfcal.sequences.static import block_sums

    log = _log()
    block_sums(log.dvel, log.dtheta, np.array([0, 10]), np.zeros(6), np.ones(6))


def _warm_propagate():
    import numpy as np

    from kfcal.models.attitude import move_sums
    from kfcal.models.params import N_PARAMS

    move_sums(_log().dtheta[:2], 0.01, np.zeros(N_PARAMS), np.zeros(3))


def _warm_update():
    import numpy as np

    from . import state
    from .restupdate import rest_update, rest_update_args, update_with_S

    L = state.DEFAULT
    n, z = L.N, np.zeros(L.N - 3)
    rest_update(np.zeros(n), np.eye(n), np.eye(3), z, np.ones(3), np.ones(3), np.zeros(6), np.ones(6), 1.0,
                *rest_update_args(L))
    update_with_S(np.zeros(n), np.eye(n), np.ones((3, 2)), np.arange(2), np.zeros(3), np.eye(3))


WARM_UPS = {"read": _warm_read, "detect": _warm_detect, "propagate": _warm_propagate, "blocks": _warm_blocks,
            "update": _warm_update}


def warm_up(stages, say=None) -> float:
    """Load or compile the kernels of ``stages`` now (saying so first when they compile, as
    :func:`start`); the ahead stages in a helper beside.  Returns the seconds it took."""
    tic = time.perf_counter()
    start(stages, AHEAD, say)
    for s in sorted(stages, key=lambda s: s in helper_stages()):  # the helper's last: from the cache then
        ready(s)
        WARM_UPS[s]()
    return time.perf_counter() - tic


def write_bytecode() -> None:
    """Byte-compile kfcal's modules beside them, where the package folders are writable and the files
    are stale (Python checks each against its source).  An editable install has no bytecode, and where
    PYTHONDONTWRITEBYTECODE is set (as on the bench machine) Python never writes it, so that every run
    compiled kfcal's sources again (0.1 s of a 1.2 s run).  Like numba's kernels beside them, this is
    the compiled form of kfcal's own code and is written on a first run only (by the helper, after
    its kernels); pip writes the same files for a regular install."""
    import compileall  # the helper's only

    dirs = package_dirs(("kfcal.models", "kfcal.sequences", "kfcal.viz"))
    if tree_writable(dirs):
        for d in dict.fromkeys(dirs):  # installed, the subpackages are inside kfcal/ (compiled with it)
            compileall.compile_dir(d, quiet=2)


if __name__ == "__main__":  # the helper: python -m kfcal.kernels STAGE...
    for _s in sys.argv[1:]:
        WARM_UPS[_s]()
        print(_s, flush=True)
    write_stamp()
    write_bytecode()
