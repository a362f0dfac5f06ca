import json
import os
import subprocess
import sys
from pathlib import Path

# The suite runs numba's kernels (its cache) in this process and in every command it starts: a run
# would otherwise start a background build of the kernels ahead of time (kfcal.aot) that changes
# which code later tests run, when.  tests/test_aot.py turns it on and checks both agree.
os.environ["KFCAL_AOT"] = "0"

import numpy as np
import pytest

from hypothesis import settings

# the property tests draw their examples from a fixed seed: the same examples on every run and in CI
settings.register_profile("kfcal", derandomize=True)
settings.load_profile("kfcal")

VECTORS_COPY = Path(__file__).parent / "data" / "test-vectors.json"  # a copy of ../shared/test-vectors.json


def _shared_vectors() -> Path | None:
    """The conventions' own test vectors beside the repository (the authority), if there."""
    for base in (Path(__file__).resolve().parents[1], Path.cwd()):
        for cand in (base.parent / "shared", base / "shared"):
            if (cand / "test-vectors.json").exists():
                return cand / "test-vectors.json"
    return None


@pytest.fixture(scope="session")
def vectors():
    """The test vectors: the shared file where the repository sits beside it, else the copy kept in
    tests/data so that a clone anywhere runs them (never skipped); where both exist they must agree."""
    shared = _shared_vectors()
    copy = json.loads(VECTORS_COPY.read_text())
    if shared is not None:
        assert json.loads(shared.read_text()) == copy, f"tests/data/test-vectors.json differs from {shared}"
    return copy


def run_cli(*args, check=True):
    """Run the real command line as a user would (a subprocess)."""
    p = subprocess.run([sys.executable, "-m", "kfcal", *map(str, args)], capture_output=True, text=True, timeout=600)
    if check and p.returncode != 0:
        raise AssertionError(f"kfcal {' '.join(map(str, args))} exited {p.returncode}:\n{p.stdout}\n{p.stderr}")
    return p


def one_line_error(p, *needles):
    """A CLI run refused as the standards want: exit 2, one line on standard error, no traceback,
    naming each of ``needles``."""
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    err = p.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err


@pytest.fixture(scope="session")
def demo_truth():
    from kfcal.api import DEMO_TRUTH
    from kfcal.models import params

    return params.from_dict(DEMO_TRUTH)


def rng(seed=0):
    return np.random.default_rng(seed)


def can_build_extensions() -> bool:
    """A C compiler and Python's headers: what the kernels' ahead-of-time build needs (kfcal.aot)."""
    import shutil
    import sysconfig

    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    return shutil.which(cc) is not None and Path(sysconfig.get_paths()["include"], "Python.h").exists()



def assert_H_matches_finite_differences(m, x):
    """A measurement object's H(x) against central differences of its h about the state ``x``."""
    import numpy as np

    H, h = m.H(x), 1e-3
    for j in range(len(x)):
        e = np.zeros(len(x))
        e[j] = h
        fd = (m.h(x + e) - m.h(x - e)) / (2 * h)
        np.testing.assert_allclose(H[:, j], fd, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(H).max()))
    return H


def fast_and_reference(seq, cfg):
    """The demo's truth simulated on ``seq`` with ``cfg`` (kfcal.sequences.simulate.SimConfig), prepared,
    and run by the fast engine and by filterpy's per-sample reference from the prior: (layout, fast, ref)."""
    from kfcal.api import DEMO_TRUTH
    from kfcal.filter import run_plan
    from kfcal.models import params
    from kfcal.runner import Options, make_engine, prepare, prior
    from kfcal.sequences.simulate import simulate_log

    log, _ = simulate_log(params.from_dict(DEMO_TRUTH), seq, cfg)
    prep = prepare(log, seq, Options())
    t0, s0, fixed = prior("hexahedron", layout=prep.layout, seq=seq)
    fast, ref = (make_engine(k, prep.layout, t0, s0, fixed, theta_lin=t0.copy()) for k in ("fast", "reference"))
    for e in (fast, ref):
        run_plan(e, prep.plan, prep.log, prep.seq, prep.noise)
    return prep.layout, fast, ref
