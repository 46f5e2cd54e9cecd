"""benchmarks/bench_fit_speed.py at a tiny size: fits, memory and start-up rows come back."""

from benchmarks import bench_fit_speed


def test_bench_fit_speed_quick(tmp_path):
    res = bench_fit_speed.main(["--quick", "--no-write"])
    rows = res["after"]["rows"]
    assert [r["P"] for r in rows] == [8] and 0.0 <= rows[0]["iou"] <= 1.0 and rows[0]["iterations"] == 3
    assert res["after"]["quadtk"].startswith(str(bench_fit_speed.ROOT))
    assert "taichi" not in res["import"]["after_import"], "importing quadtk must not start Taichi"
    assert "taichi" in res["rss"]["after_job"] and res["rss"]["peak_rss_mb"] > 100
    assert "error" not in res["export"]
