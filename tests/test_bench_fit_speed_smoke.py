"""benchmarks/bench_fit_speed.py at a tiny size: fits, memory and start-up rows come back."""

from benchmarks import bench_fit_speed


def test_bench_fit_speed_quick(tmp_path):
    res = bench_fit_speed.main(["--quick", "--no-write", "--fine"])
    rows = res["after"]["rows"]
    assert [r["P"] for r in rows] == [8] and 0.0 <= rows[0]["iou"] <= 1.0 and rows[0]["iterations"] == 3
    assert res["after"]["quadtk"].startswith(str(bench_fit_speed.ROOT))
    assert "taichi" not in res["import"]["after_import"], "importing quadtk must not start Taichi"
    assert "taichi" in res["rss"]["after_job"] and res["rss"]["peak_rss_mb"] > 100
    assert "error" not in res["export"]
    fine = res["fine"]  # the 0.2 m row, at a 16 x 16 x 40 corner in the quick mode
    assert fine["voxels"] == 16 * 16 * 40 and fine["iterations"] == 3 and fine["peak_rss_mb"] > 100, fine
