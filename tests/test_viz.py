"""The Rerun recording, written by the real CLI and read back."""
import numpy as np
import pytest

from conftest import run_cli
from kfcal.result import load_result
from kfcal.models import params

rerun = pytest.importorskip("rerun", reason="rerun-sdk is the optional viewer extra ([viz])")


def test_rerun_save_recording_matches_result(tmp_path):
    from kfcal.viz.rerun_stream import read_states, state_entity

    d = tmp_path / "sim"
    run_cli("simulate", d, "--scheme", "24-position", "--static", "10", "--rate", "100", "--seed", "7")
    rrd = tmp_path / "cal.rrd"
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "r.json", "--rerun-save", rrd)
    res = load_result(d / "r.json")
    assert res.extra["recording"] == str(rrd.resolve())
    rec = read_states(str(rrd))
    for i, (n, u) in enumerate(zip(params.NAMES, params.UNITS)):
        e = rec["/" + state_entity(n)]
        assert e["names"][0] == f"{n} [{u}]"  # the conventions' unit in the series name
        assert len(e["scalars"]) > 24  # a convergence history, not just the end
        last = np.array(e["scalars"][-1])
        v, s = res.values[i], res.sigma[i]
        np.testing.assert_allclose(last, [v, v + 3 * s, v - 3 * s], rtol=1e-12, atol=1e-12 * max(1.0, abs(v)))
        assert np.all(np.diff(e["time_ns"]) >= 0)
    # the rest / moving timeline is the detected intervals
    m = rec["/motion"]
    t = np.array(m["time_ns"]) / 1e9
    val = np.array(m["scalars"])[:, 0]
    starts, ends = t[val == 1.0], t[val == 0.0]
    np.testing.assert_allclose(starts, [p["t_start"] for p in res.positions], atol=1e-9)
    np.testing.assert_allclose(ends, [p["t_end"] for p in res.positions], atol=1e-9)
    assert "/innovations/accel" in rec and "/innovations/gyro" in rec and "/innovations/contact" in rec
    labels = rec["/positions"]["text"]
    assert labels[0] == "position 1: face 1 on slab, face 2 on block" and len(labels) == 24
    assert any(x.startswith("done:") for x in rec["/events"]["text"])
