"""bench_memorise --quick: a row trains on its own frames, is scored on them beside the fitter's
ceiling, is kept and reused; every variant's settings build."""


def test_every_variant_builds(tmp_path):
    from argparse import Namespace

    from benchmarks.bench_memorise import VARIANTS, row_config

    args = Namespace(quick=True, data=tmp_path / "data", log=lambda m: None)
    for name in VARIANTS:
        cfg = row_config(name, 1, 30, args)
        assert cfg.data.train == cfg.data.val and not cfg.data.augment and cfg.optim.warmup == 3
    assert row_config("lr-anchors10", 1, 30, args).optim.lr_mult.anchors == 10.0


def test_bench_memorise_quick_trains_scores_and_reuses_rows(tmp_path):
    from benchmarks.bench_memorise import main

    args = ["--quick", "--variants", "tiny,lr-anchors10", "--frames", "1", "--steps", "3", "--no-write",
            "--data", str(tmp_path / "data"), "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "res")]
    res = main(args)
    assert [r["variant"] for r in res["rows"]] == ["tiny", "lr-anchors10"]
    for r in res["rows"]:
        assert r["step"] == 3 and 0 <= r["iou"] <= 1 and 0 <= r["miou"] <= 1 and r["s_per_step"] > 0
        assert [s for s, _, _ in r["curve"]] == [1, 2, 3]
    c = res["ceilings"][1]
    assert c["primitives"] == 40 and 0 < c["iou"] <= 1
    assert "| tiny | 1 | 3 |" in res["markdown"] and "bench_memorise:start" in res["markdown"]
    again = main(args)  # finished rows and the ceiling are read back, nothing trains again
    assert again["rows"] == res["rows"] and not (tmp_path / "runs" / "tiny-1f-3" / "checkpoints" / "step-000004.pt").exists()
