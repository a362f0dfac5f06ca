"""The kernels built ahead of time (kfcal.aot, kfcal.models.jit): a first run builds them in the
background, the next run loads them without numba and gives the same result to the last bit;
arguments of other types go to numba; a stale or failed build is not used."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import can_build_extensions, run_cli
from kfcal import aot

posix = pytest.mark.skipif(sys.platform == "win32", reason="the ahead-of-time build is POSIX-only (fcntl locks)")


def _env(cache: Path, on: str = "1") -> dict:
    return {**os.environ, "NUMBA_CACHE_DIR": str(cache), "KFCAL_AOT": on, "PYTHONWARNINGS": "ignore"}


def _py(code: str, env: dict, cwd: Path) -> str:
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=cwd, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    return p.stdout


def _imported(stderr: str) -> set:
    """The modules a ``python -X importtime`` process imported."""
    return {line.rsplit("|", 1)[-1].strip() for line in stderr.splitlines() if line.startswith("import time:")}


def _numba(modules: set) -> set:
    return {m for m in modules if m.split(".")[0] in ("numba", "llvmlite")}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A user's first run with an empty kernel cache (numba compiles), and the build it starts."""
    if sys.platform == "win32":
        pytest.skip("the ahead-of-time build is POSIX-only (fcntl locks): runs keep numba's kernels")
    if not can_build_extensions():
        pytest.skip("no C compiler or Python headers here: runs keep numba's kernels")
    tmp = tmp_path_factory.mktemp("aot")
    data, cache = tmp / "data", tmp / "cache"
    run_cli("simulate", data, "--scheme", "24-position", "--static", "6", "--rate", "50", "--seed", "4")
    cmd = [sys.executable, "-m", "kfcal", "calibrate", str(data / "log.csv"), "--sequence", str(data / "sequence.toml")]
    first = subprocess.run(cmd + ["-o", str(tmp / "jit.json")], capture_output=True, text=True, env=_env(cache),
                           cwd=tmp, timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr
    assert "building the kernels ahead of time in the background" in first.stderr
    path = aot.wait_for(str(cache), 300)  # the builder starts as the run ends
    assert path is not None, aot.failed(str(cache))
    return {"tmp": tmp, "data": data, "cache": cache, "cmd": cmd, "module": Path(path)}


def test_the_next_run_loads_the_built_kernels_without_numba_and_agrees_to_the_bit(built):
    tmp, cache = built["tmp"], built["cache"]
    second = subprocess.run([sys.executable, "-X", "importtime", *built["cmd"][1:], "-o", str(tmp / "aot.json")],
                            capture_output=True, text=True, env=_env(cache), cwd=tmp, timeout=600)
    assert second.returncode == 0, second.stdout + second.stderr
    imported = _imported(second.stderr)
    assert "kfcal.sequences.csvfast" in imported and not _numba(imported)
    assert "compiling kernels" not in second.stderr and "building the kernels" not in second.stderr
    r_jit, r_aot = (json.loads((tmp / f).read_text()) for f in ("jit.json", "aot.json"))
    assert set(r_aot) == set(r_jit) and "covariance" in r_aot
    # estimates, sigmas, positions, health, log; not the time each file was made
    assert [k for k in r_aot if r_aot[k] != r_jit[k] and k != "created_utc"] == []


def test_arguments_of_other_types_go_to_numba(built):
    """The built code trusts its argument types; a call with others is numba's compile of the same source."""
    code = """
import sys
import numpy as np
from kfcal.sequences.static import block_sums
from kfcal.models import jit
rng = np.random.default_rng(1)
dv, dth = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
edges, med, lim = np.array([0, 20, 50]), np.zeros(6), np.full(6, 1.5)
a = block_sums(dv, dth, edges, med, lim)
print(jit.aot_loaded(), 'numba' in sys.modules)
b = block_sums(dv, dth, np.array([0, 0, 20, 20, 50, 50])[::2], med, lim)   # edges not contiguous
c = block_sums(dv.astype(np.float32), dth, edges, med, lim)                   # another element type
print('numba' in sys.modules, all(np.array_equal(x, y) for x, y in zip(a, b)))
print(all(np.allclose(x, y, rtol=1e-6) for x, y in zip(a, c)))
"""
    assert _py(code, _env(built["cache"]), built["tmp"]).split() == ["True", "False", "True", "True", "True"]


def test_a_stale_or_failed_build_is_not_used(built, tmp_path):
    """The manifest names the files the module was built from: one of them changed, the module is not
    loaded; a failed build is not retried while its sources are the same."""
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(built["cache"], d, ignore=shutil.ignore_patterns("*.lock"))
    assert aot.current(str(d)) == str(d / built["module"].name)
    m = json.loads((d / aot.manifest_name()).read_text())
    f0 = next(iter(m["files"]))
    m["files"][f0][0] += 1  # as if that file had been edited since the build
    (d / aot.manifest_name()).write_text(json.dumps(m))
    assert aot.current(str(d)) is None
    m["files"][f0][0] -= 1
    (d / aot.manifest_name()).write_text(json.dumps(m))
    assert aot.current(str(d)) is not None
    # a failure, recorded with the sources it was for
    (d / aot.failed_name()).write_text("CompileError: no compiler\n" + json.dumps(m) + "\n")
    assert aot.failed(str(d)) == "CompileError: no compiler"
    m["files"][f0][1] += 1
    (d / aot.failed_name()).write_text("CompileError: no compiler\n" + json.dumps(m) + "\n")
    assert aot.failed(str(d)) is None  # its sources changed: worth another try
    p = subprocess.run([sys.executable, "-c", "import kfcal.models.jit as j; print(j.AOT_PATH)"], capture_output=True,
                       text=True, env=_env(d, on="0"), cwd=tmp_path)
    assert p.stdout.strip() == "None"  # KFCAL_AOT=0: not loaded


@posix
def test_a_build_without_a_compiler_fails_once_and_runs_go_on(tmp_path):
    """No C compiler: the build records why and is not started again; runs keep numba's kernels."""
    cache = tmp_path / "cache"
    env = {**_env(cache), "CC": str(tmp_path / "no-such-compiler")}
    p = subprocess.run(aot.builder_command(), capture_output=True, text=True, env={**env, "KFCAL_AOT": "0"},
                       cwd=tmp_path, timeout=600)
    assert p.returncode == 1
    why = _py("import kfcal.aot as a; print(a.failed())", env, tmp_path)
    assert "compiler" in why.lower(), why
    code = ("import numba, kfcal.aot as a; from kfcal.sequences.static import block_sums\n"
            "print(a.wanted(), a.current())")
    assert _py(code, env, tmp_path).split() == ["False", "None"]


def test_kernel_argument_types_are_read_as_written():
    from kfcal.models.jit import parse_types

    assert parse_types("u1[::1] f8[:, ::1] f8[:, :] i8 f8") == (("u1", 1, True), ("f8", 2, True), ("f8", 2, False),
                                                                ("i8", 0, False), ("f8", 0, False))
    for bad in ("f4", "u1", "c16[:]"):
        with pytest.raises(ValueError):
            parse_types(bad)


def test_a_followed_run_and_the_other_commands_need_no_numba_either(built):
    """--early-stop follows the file (the follower's warm-up calls every kernel with a run's types),
    the batch solver, and apply (the reader's raw rows): the built kernels serve them all."""
    tmp, data, calibrate = built["tmp"], built["data"], built["cmd"][1:]
    for args in ([*calibrate, "--early-stop", "-o", str(tmp / "es.json")],
                 [*calibrate, "--method", "batch", "-o", str(tmp / "b.json")],
                 ["-m", "kfcal", "apply", str(tmp / "jit.json"), str(data / "log.csv"), "-o", str(tmp / "c.csv")]):
        p = subprocess.run([sys.executable, "-X", "importtime", *args], capture_output=True, text=True,
                           env=_env(built["cache"]), cwd=tmp, timeout=600)
        assert p.returncode == 0, p.stdout + p.stderr
        assert "kfcal.sequences.csvfast" in _imported(p.stderr) and not _numba(_imported(p.stderr)), args
