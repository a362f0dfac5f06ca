import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

def _find_shared() -> Path:
    for base in (Path(__file__).resolve().parents[1], Path.cwd()):
        for cand in (base.parent / "shared", base / "shared"):
            if (cand / "test-vectors.json").exists():
                return cand
    pytest.skip("shared/test-vectors.json not found beside the repository")


@pytest.fixture(scope="session")
def vectors():
    return json.loads((_find_shared() / "test-vectors.json").read_text())


def run_cli(*args, check=True):
    """Run the real command line as a user would (a subprocess)."""
    p = subprocess.run([sys.executable, "-m", "kfcal", *map(str, args)], capture_output=True, text=True, timeout=600)
    if check and p.returncode != 0:
        raise AssertionError(f"kfcal {' '.join(map(str, args))} exited {p.returncode}:\n{p.stdout}\n{p.stderr}")
    return p


@pytest.fixture(scope="session")
def demo_truth():
    from kfcal.api import DEMO_TRUTH
    from models import params

    return params.from_dict(DEMO_TRUTH)


def rng(seed=0):
    return np.random.default_rng(seed)
