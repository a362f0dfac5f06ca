"""The benchmark script runs as a user runs it (timings are its output, not asserted here)."""
import json

from conftest import run_cli


def test_bench_runs_and_reports_each_case(tmp_path):
    """The filter, end to end (kfcal's CSV, a PSINS-style pulse file, a vendor CSV), the filterpy loop."""
    out = tmp_path / "bench.json"
    what = ["filter", "end_to_end", "end_to_end_psins", "end_to_end_vendor", "filterpy"]
    p = run_cli("bench", "--rates", "200", "--sizes", "3e4", "--what", *what,
                "--repeat", "1", "--no-latency", "--no-headline", "--no-study", "--json", out)
    rows = json.loads(out.read_text())
    assert [r["what"] for r in rows] == what, p.stdout
    filt, e2e, psins, vendor, fp = rows
    assert filt["samples"] == e2e["samples"] == psins["samples"] == vendor["samples"] > 20000  # the same log
    assert fp["samples"] == 20000  # the filterpy loop over the log's first 20 000 samples
    for r in rows:
        assert r["samples_per_s"] > 0 and r["peak_rss_mb"] > 0
    assert "failed" not in p.stdout
