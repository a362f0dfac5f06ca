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


def test_followed_early_stop_recording_guidance_and_sigma_over_target(tmp_path):
    """A followed, early-stopping run as a user runs it: the recording holds the 35 sigma / target series
    (ending at the result's sigma over the targets in force), the guidance at every position, and the
    terminal printed the same guidance."""
    import re

    from kfcal.earlystop import DEFAULT_TARGETS
    from kfcal.follow.guidance import describe_move
    from kfcal.sequences.seqfile import load_sequence
    from kfcal.viz.blueprint import AT_TARGET
    from kfcal.viz.rerun_stream import read_states, ratio_entity

    d = tmp_path / "sim"
    run_cli("simulate", d, "--scheme", "24-position", "--static", "12", "--rate", "100", "--seed", "31")
    rrd = tmp_path / "es.rrd"
    out = run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "r.json", "--follow",
                  "--idle-timeout", "1", "--early-stop", "--target", "gyro_bias=0.006", "--rerun-save", rrd).stdout
    res = load_result(d / "r.json")
    info = res.extra["follow"]
    n, total = info["positions_done"], info["positions_total"]
    assert info["stop_reason"] == "early_stop" and n < total
    rec = read_states(str(rrd))

    # 35 sigma / target series: every state but dgamma0, against the targets in force (the override too)
    ratios = {k for k in rec if k.startswith("/sigma_over_target/") and k != "/" + AT_TARGET}
    targeted = [x for x in params.NAMES if x != "dgamma0"]
    assert ratios == {"/" + ratio_entity(x) for x in targeted} and len(ratios) == 35
    tgt = {**DEFAULT_TARGETS, "gyro_bias": 0.006}
    for x in targeted:
        e = rec["/" + ratio_entity(x)]
        assert "log10(σ/target)" in e["names"][0]
        assert len(e["scalars"]) > n  # a history, not just the end
        i = params.INDEX[x]
        np.testing.assert_allclose(e["scalars"][-1][0], np.log10(res.sigma[i] / tgt[params.GROUP_OF[x]]),
                                   rtol=1e-9, atol=1e-12)
    line = np.array(rec["/" + AT_TARGET]["scalars"])
    assert np.all(line == 0.0) and rec["/" + AT_TARGET]["time_ns"][-1] >= rec["/" + ratio_entity("Bax")]["time_ns"][-1]

    # the guidance: rewritten at the start of every position's rest and at its end
    docs = rec["/guidance"]["documents"]
    seq = load_sequence(d / "sequence.toml")
    for k in range(1, n + 1):
        mine = [x for x in docs if x.startswith(f"## Position {k} of {total}:")]
        assert any("### At rest:" in x for x in mine) and any("### Rest ended" in x or "# Done" in x for x in mine), k
        if k < n:  # the next move in words, as the terminal printed it
            a, b = seq.positions[k - 1], seq.positions[k]
            assert any(f"### Next, position {k + 1}: {describe_move(a, b)}" in x for x in mine), k
            printed = [ln for ln in out.splitlines() if ln.startswith(f"pos {k}/{total} ") and " done " in ln]
            assert len(printed) == 1 and f"next {k + 1}: {describe_move(a, b, short=True)}" in printed[0], k
    assert docs[-1].startswith(f"## Position {n} of {total}") and "Done: the early-stop rule is met" in docs[-1]
    assert out.splitlines()[-1].startswith("note:") and any(
        ln.startswith(f"pos {n}/{total} ") and "early-stop rule met: stop tumbling" in ln for ln in out.splitlines())
    # the predicted early stop, once the log has shown a rest and a move, is the position the run stopped at
    ends = [x for x in docs if "### Rest ended" in x]
    predicted = [int(m.group(1)) for x in ends for m in [re.search(r"predicted after position (\d+)", x)] if m]
    assert len(predicted) == n - 1 and all(abs(q - n) <= 1 for q in predicted[1:]), predicted
    # the cube now and, ghosted, in the next position
    assert "/world/next" in rec and "/world/cube" in rec
