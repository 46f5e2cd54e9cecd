"""Smoke test of benchmarks/bench_fit.py: a tiny run end to end (no timing assertions)."""

from benchmarks import bench_fit


def test_bench_fit_quick_runs(tmp_path):
    out = tmp_path / "B.md"
    res = bench_fit.main(["--quick", "--no-write", "--output", str(out), "--plot", str(tmp_path / "p.png")])
    r, T = res["results"], res["tables"]
    # loss study: both shapes x both losses, one scene
    assert {(x["shape"], x["loss"]) for x in r["loss_rows"]} == {(s, l) for s in bench_fit.SHAPES for l in bench_fit.LOSSES}
    assert set(r["best_loss"]) == set(bench_fit.SHAPES)
    # sweep: every shape x budget, each with its chosen loss
    assert set(r["sweep"]) == {(s, p) for s in bench_fit.SHAPES for p in (4, 8)}
    for x in r["sweep_rows"]:
        assert x["loss"] == r["best_loss"][x["shape"]]
        assert 0 <= x["iou"] <= 1 and 0 <= x["miou"] <= 1 and x["hull_pairs"] > 0 and x["iterations"] >= 1
    # objects: 3 objects x 2 shapes x 2 budgets, with a thin part of at most 2 voxels
    assert len(r["object_rows"]) == 3 * 2 * 2
    assert all(o["thin_voxels"] > 0 and 1 <= o["thin_thickness"] <= 2 for o in r["objects"])
    assert all(0 <= x["thin_recall"] <= 1 for x in r["object_rows"])
    assert len(T["sweep"][1]) == 4 and len(T["losses"][1]) == 4 and len(T["objects"][1]) == 12
    md = res["markdown"]
    assert md.startswith(bench_fit.MARK_START) and md.endswith(bench_fit.MARK_END)
    assert "superquadric" in md and "gaussian" in md
    assert not out.exists() and not (tmp_path / "p.png").exists()


def test_bench_fit_quick_full_grid_writes_table_and_plot(tmp_path):
    out, png = tmp_path / "B.md", tmp_path / "p.png"
    res = bench_fit.main(["--quick", "--full", "--output", str(out), "--plot", str(png)])
    r = res["results"]
    # the full-grid sweep: every scene x budget x shape, each with its chosen loss
    assert {(x["seed"], x["P"], x["shape"]) for x in r["full_rows"]} == {
        (1, p, s) for p in (8, 16) for s in bench_fit.SHAPES}
    assert all(x["loss"] == r["best_loss"][x["shape"]] and x["iterations"] <= 2 for x in r["full_rows"])
    assert set(r["full"]) == {(s, p) for s in bench_fit.SHAPES for p in (8, 16)}
    text = out.read_text()
    assert "### Full grid (200x200x16): 1 scenes" in text and bench_fit.MARK_END in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
