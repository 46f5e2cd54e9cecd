"""Smoke test of the benchmark script: it runs end to end on a tiny grid (no timing assertions)."""

from benchmarks import bench_mixture


def test_bench_quick_runs_and_reports_every_size(tmp_path):
    res = bench_mixture.main(["--quick", "--no-write", "--no-first-call", "--output", str(tmp_path / "B.md")])
    rows = res["table"]
    assert [r[0] for r in rows] == [str(p) for p in bench_mixture.QUICK_SIZES]
    for r in rows:
        assert len(r) == len(bench_mixture.HEADERS)
        assert r[2] != "—" and r[3] != "—", "taichi timings missing"
        assert r[4] != "—" and r[5] != "—", "twin timings missing"
    assert bench_mixture.MARK_START in res["markdown"] and bench_mixture.MARK_END in res["markdown"]
    assert not (tmp_path / "B.md").exists()
