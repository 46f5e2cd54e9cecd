"""Smoke test of benchmarks/bench_export.py: a tiny run end to end (no timing assertions)."""

from benchmarks import bench_export


def test_bench_export_quick_runs(tmp_path):
    res = bench_export.main(["--primitives", "20", "--repeats", "1", "--no-write", "--output", str(tmp_path / "B.md")])
    rows = res["rows"]
    assert len(rows) == 9 and all(t >= 0 and tmin <= t for _, t, tmin, _ in rows)
    assert all(size > 0 for what, _, _, size in rows if "export_file" in what or "write_mesh" in what)
    md = res["markdown"]
    assert md.startswith(bench_export.MARK_START) and md.endswith(bench_export.MARK_END)
    assert "20 superquadrics" in md and "5,320 vertices" in md  # 20 x 266
    assert not (tmp_path / "B.md").exists()
