"""The benchmark script runs as a user runs it (timings are its output, not asserted here)."""
import json

from conftest import run_cli


def test_bench_runs_and_reports_each_case(tmp_path):
    """The filter, end to end (kfcal's CSV, a PSINS-style pulse file, a vendor CSV), the filterpy loop."""
    out = tmp_path / "bench.json"
    what = ["filter", "end_to_end", "end_to_end_psins", "end_to_end_vendor", "filterpy"]
    p = run_cli("bench", "--rates", "200", "--sizes", "3e4", "--what", *what,
                "--repeat", "1", "--no-latency", "--no-headline", "--no-study", "--no-startup", "--json", out)
    rows = json.loads(out.read_text())
    assert [r["what"] for r in rows] == what, p.stdout
    filt, e2e, psins, vendor, fp = rows
    assert filt["samples"] == e2e["samples"] == psins["samples"] == vendor["samples"] > 20000  # the same log
    assert fp["samples"] == 20000  # the filterpy loop over the log's first 20 000 samples
    for r in rows:
        assert r["samples_per_s"] > 0 and r["peak_rss_mb"] > 0
    assert "failed" not in p.stdout


def test_bench_start_rows_and_kernel_costs(tmp_path):
    """``kfcal bench --kernels``: a cold and a warm start in new processes, and what each kernel of a
    run costs to compile, by stage (every kernel a run surely calls is there)."""
    from kfcal.kernels import STAGES

    d = tmp_path / "log"
    run_cli("simulate", d, "--scheme", "24-position", "--static", "6", "--rate", "50", "--seed", "3")
    out = tmp_path / "start.json"
    # the suite runs with the ahead-of-time build off (tests/conftest.py): its rows are the README's
    # measurements; tests/test_aot.py checks the build and what it gives
    p = run_cli("bench", "--kernels", "--startup-log", d, "--repeat", "1", "--json", out)
    rows = {r["what"]: r for r in json.loads(out.read_text())}
    assert set(rows) == {"start_cold", "start_warm", "compile"}, p.stdout
    assert rows["start_cold"]["samples"] == rows["start_warm"]["samples"] > 10000
    assert rows["start_cold"]["median_s"] > rows["start_warm"]["median_s"] > 0  # the cold one compiles
    comp = rows["compile"]
    assert set(STAGES) <= set(comp["stages"]) and all(comp["stages"][s] > 0 for s in STAGES)
    for s, ks in STAGES.items():
        for k in ks:
            assert comp["kernels"].get(f"{k.module}.{k.name}", 0) > 0, (k, comp["kernels"])
