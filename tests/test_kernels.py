"""The compiled kernels: where they are cached (a read-only install keeps them per user), what a first
run says, and that a second run compiles nothing.  (Compile times are the bench's business.)"""
import json
import os
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
LINE = "compiling kernels, first run only"


def _install(dest: Path, *pip_args: str) -> Path:
    """A non-editable install of the project into dest/site (built from a copy: the clone is left as it is)."""
    src = dest / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for name in ("kfcal", "models", "sequences", "viz"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    site = dest / "site"
    p = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site),
                        *pip_args, str(src)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert (site / "kfcal" / "models" / "attitude.py").exists()
    return site


def _read_only_runner(site: Path):
    """A way to run a command with ``site`` truly read-only: permissions for a user; for root (whom
    permissions do not stop) a read-only bind mount in a mount namespace of the command's own."""
    if os.geteuid() != 0:
        for p in [site, *site.rglob("*")]:
            if p.is_dir():
                p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
        return lambda cmd, **kw: subprocess.run(cmd, **kw)
    wrap = ["unshare", "--mount", "sh", "-c", f'mount --bind -o ro "{site}" "{site}" && exec "$@"', "sh"]
    probe = subprocess.run(wrap + ["touch", str(site / "probe")], capture_output=True, text=True)
    if shutil.which("unshare") is None or "Read-only file system" not in probe.stderr:
        pytest.skip(f"cannot make a folder read-only for root here (unshare/mount: {probe.stderr.strip()!r})")
    return lambda cmd, **kw: subprocess.run(wrap + cmd, **kw)


def _files(d: Path) -> dict:
    return {str(p.relative_to(d)): (p.stat().st_mtime_ns, p.stat().st_size) for p in d.rglob("*") if p.is_file()}


def test_read_only_install_compiles_once_into_the_user_cache(tmp_path):
    """Installed where it cannot write (a root-built image run by a user, a shared install): the first
    run says it compiles and keeps the kernels in the per-user cache; the second compiles nothing."""
    site = _install(tmp_path)
    data = tmp_path / "data"
    run_cli("simulate", data, "--scheme", "24-position", "--static", "6", "--rate", "50", "--seed", "4")
    installed = _files(site)
    run = _read_only_runner(site)
    cache_home = tmp_path / "cache-home"
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(site), XDG_CACHE_HOME=str(cache_home), PYTHONWARNINGS="ignore")
    cmd = [sys.executable, "-m", "kfcal", "calibrate", str(data / "log.csv"), "--sequence",
           str(data / "sequence.toml"), "-o"]
    where = run([sys.executable, "-c", "import kfcal, os; print(kfcal.__file__, os.environ['NUMBA_CACHE_DIR'])"],
                capture_output=True, text=True, env=env, cwd=tmp_path)
    assert where.stdout.split() == [str(site / "kfcal" / "__init__.py"), str(cache_home / "kfcal" / "numba")], \
        where.stdout + where.stderr
    first = run(cmd + [str(tmp_path / "r1.json")], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr
    assert LINE in first.stderr and LINE not in first.stdout
    cache = _files(cache_home)
    kernels = [Path(f).name.split(".py3")[0] for f in cache if f.endswith(".nbc")]
    from kfcal.kernels import RUN_STAGES, STAGES

    want = {f"{k.module.rsplit('.', 1)[1]}.{k.name}" for s in RUN_STAGES for k in STAGES[s]}
    assert want <= {k.rsplit("-", 1)[0] for k in kernels}, (want, kernels)  # every kernel a run calls, cached
    # one compiled signature a kernel: what the helper process compiled ahead is what the run called
    assert sorted(kernels) == sorted(set(kernels)), kernels
    assert _files(site) == installed  # nothing written beside the code
    second = run(cmd + [str(tmp_path / "r2.json")], capture_output=True, text=True, env=env, cwd=tmp_path,
                 timeout=600)
    assert second.returncode == 0, second.stdout + second.stderr
    assert LINE not in second.stderr + second.stdout
    assert _files(cache_home) == cache  # numba writes a kernel's files whenever it compiles one: none
    r1, r2 = (json.loads((tmp_path / f"r{i}.json").read_text()) for i in (1, 2))
    assert r1["parameters"] == r2["parameters"] and r1["covariance"] == r2["covariance"]
    # a user's own cache folder wins
    own = run([sys.executable, "-c", "import kfcal, os; print(os.environ['NUMBA_CACHE_DIR'])"],
              capture_output=True, text=True, env={**env, "NUMBA_CACHE_DIR": str(tmp_path / "mine")}, cwd=tmp_path)
    assert own.stdout.strip() == str(tmp_path / "mine")


def _cache_dir_in(env_extra: dict, cwd: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    p = subprocess.run([sys.executable, "-c", "import kfcal; print(kfcal.kernel_cache_dir())"],
                       capture_output=True, text=True, env={**env, **env_extra}, cwd=cwd)
    assert p.returncode == 0, p.stderr
    return p.stdout.strip()


def test_a_cache_folder_others_can_write_is_not_used(tmp_path, monkeypatch):
    """numba's cache files are pickles: a per-user folder that others may write to is refused (the
    private temporary folder is used instead)."""
    import kfcal

    monkeypatch.setattr(kfcal.cachedir, "_writable", lambda path: False)  # as if installed read-only
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)  # TMPDIR read again
    assert kfcal.kernel_cache_dir() == str(tmp_path / "xdg" / "kfcal" / "numba")
    assert stat.S_IMODE(os.stat(tmp_path / "xdg" / "kfcal" / "numba").st_mode) == 0o700
    os.chmod(tmp_path / "xdg" / "kfcal" / "numba", 0o777)
    uid = os.getuid()
    assert kfcal.kernel_cache_dir() == str(tmp_path / "tmp" / f"kfcal-numba-{uid}")
    os.chmod(tmp_path / "tmp" / f"kfcal-numba-{uid}", 0o777)
    fresh = kfcal.kernel_cache_dir()  # neither is safe: a new private folder (compiles every run)
    assert Path(fresh).parent == tmp_path / "tmp" and Path(fresh).name.startswith("kfcal-numba-")
    assert stat.S_IMODE(os.stat(fresh).st_mode) == 0o700


def test_a_writable_tree_keeps_numbas_default(tmp_path):
    """Where the code's folders are writable (this source tree) numba's own place is kept (beside
    the code), and a user's NUMBA_CACHE_DIR is respected."""
    assert _cache_dir_in({}, tmp_path) == "None"
    assert _cache_dir_in({"NUMBA_CACHE_DIR": str(tmp_path / "c")}, tmp_path) == str(tmp_path / "c")


def test_missing_kernels_are_told_without_compiling(tmp_path):
    """With an empty cache every kernel of a run is missing, and finding that out compiles nothing;
    --quiet keeps the first run's line off the screen."""
    code = ("import kfcal.kernels as k, numba\n"
            "m = k.missing(k.RUN_STAGES)\n"
            "print(len(m), sum(len(k._dispatcher(x).signatures) for x in m))\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty")}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    n, compiled = map(int, p.stdout.split())
    from kfcal.kernels import STAGES

    assert n == sum(len(v) for v in STAGES.values()) and compiled == 0
    # a run that fails at once (no such log) has already told what it will compile, unless --quiet
    seq = tmp_path / "s.toml"
    seq.write_text('[site]\nlatitude_deg = 45.0\n\n[sequence]\nscheme = "24-position"\n')
    args = [sys.executable, "-m", "kfcal", "calibrate", str(tmp_path / "none.csv"), "--sequence", str(seq), "-o",
            str(tmp_path / "r.json")]
    loud = subprocess.run(args, capture_output=True, text=True, env=env, cwd=tmp_path)
    quiet = subprocess.run(args + ["--quiet"], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert loud.returncode == quiet.returncode == 2
    assert LINE in loud.stderr and LINE not in quiet.stderr + quiet.stdout


def test_kernels_load_without_scipy_and_numba_still_types_blas(tmp_path):
    """numba's start imports scipy.linalg for one check (kfcal.blascheck answers it from whether scipy
    is installed): loading a kernel imports no scipy.linalg, and a kernel that does call a BLAS
    (np.dot of two vectors, here a user's own) still compiles to numpy's value."""
    code = ("import sys, numpy as np, kfcal\n"
            "from kfcal.sequences.csvfast import parse_rows\n"
            "rows = parse_rows(b'1,2,3,4,5,6,7\\n')[0]\n"
            "before = 'scipy.linalg' in sys.modules\n"
            "import numba, numba.np.arraymath as am\n"
            "dot = numba.njit(lambda a, b: np.dot(a, b))\n"
            "a, b = np.arange(5.0), np.linspace(1, 2, 5)\n"
            "print(before, am._HAVE_BLAS, dot(a, b) == a @ b, rows.sum())\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "c")}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["False", "True", "True", "28.0"]


def _fresh_bytecode(py: Path) -> bool:
    """Is there bytecode for py that Python would load (its header's source time and size match)?"""
    import importlib.util

    pyc = Path(importlib.util.cache_from_source(str(py)))
    if not pyc.exists():
        return False
    head = pyc.read_bytes()[:16]
    st = py.stat()
    return int.from_bytes(head[8:12], "little") == int(st.st_mtime) & 0xFFFFFFFF and \
        int.from_bytes(head[12:16], "little") == st.st_size & 0xFFFFFFFF


def test_a_first_run_leaves_kfcals_bytecode_where_python_writes_none(tmp_path):
    """An install with no bytecode (editable, or pip --no-compile) run where PYTHONDONTWRITEBYTECODE is set
    compiled kfcal's sources in every run; the first run's helper writes them once, beside the kernels."""
    from kfcal.kernels import _cpus

    if _cpus() < 2:
        pytest.skip("one core: no helper process")
    site = _install(tmp_path, "--no-compile")
    sources = sorted((site / "kfcal").rglob("*.py"))
    assert len(sources) > 40 and not any(_fresh_bytecode(p) for p in sources)
    data = tmp_path / "data"
    run_cli("simulate", data, "--scheme", "24-position", "--static", "6", "--rate", "50", "--seed", "4")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(site), PYTHONDONTWRITEBYTECODE="1", PYTHONWARNINGS="ignore")
    p = subprocess.run([sys.executable, "-m", "kfcal", "calibrate", str(data / "log.csv"), "--sequence",
                        str(data / "sequence.toml"), "-o", str(tmp_path / "r.json")],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert p.returncode == 0 and LINE in p.stderr, p.stdout + p.stderr
    deadline = time.time() + 120  # the helper may finish after the run: it is left to do so
    while not all(_fresh_bytecode(py) for py in sources) and time.time() < deadline:
        time.sleep(0.5)
    assert [str(py) for py in sources if not _fresh_bytecode(py)] == []


def test_a_first_run_starts_its_helper_before_numba_and_a_later_one_none(tmp_path):
    """No stamp of a compile beside the kernels: the helper starts before numba is imported, compiles
    its stages and leaves the stamp; with the stamp, no helper starts; a changed kernel module (another
    stamp) is a first run again."""
    from kfcal.kernels import _cpus

    if _cpus() < 2:
        pytest.skip("one core: no helper process")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    first = ("import sys, kfcal.kernels as k\n"
             "k.start_early()\n"
             "print(k._helper is not None and k._helper.early, 'numba' in sys.modules)\n"
             "k.start(k.AHEAD)\n"
             "[k.ready(s) for s in k.AHEAD]\n"
             "k._helper.proc.wait(120)\n"
             "print(k._helper.proc.returncode)\n")
    p = subprocess.run([sys.executable, "-c", first], capture_output=True, text=True, env=env, cwd=tmp_path,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["True", "False", "0"], p.stdout
    assert (tmp_path / "cache" / "kfcal-kernels.stamp").exists()
    later = "import kfcal.kernels as k\nk.start_early()\nprint(k._helper is None, k.missing(k.AHEAD) == [])\n"
    p = subprocess.run([sys.executable, "-c", later], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert p.stdout.split() == ["True", "True"], p.stdout + p.stderr
    stamp = tmp_path / "cache" / "kfcal-kernels.stamp"
    stamp.write_text(stamp.read_text().replace("kfcal.restupdate ", "kfcal.restupdate 0"))
    again = "import kfcal.kernels as k\nk.start_early()\nprint(k._helper is not None)\nk.start(k.AHEAD)\n" \
            "print(k._helper is None)\n"
    p = subprocess.run([sys.executable, "-c", again], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert p.stdout.split() == ["True", "True"], p.stdout + p.stderr  # started, then stopped: nothing to do
