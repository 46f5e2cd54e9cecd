"""bench_train --quick: variants covering every option train, resume, are evaluated, and the prior is scored."""

import json


#: Variants the quick run trains: between them every option of the variants (shape, prune-split,
#: loss kind, ray head, grid- and evidence-placed anchors, residual refine, one supervised block,
#: visible loss, a frozen trunk stage, the loss weights, in-bin offsets, the rendering loss, capped
#: exponents, the head's threshold, the learning rate, the occupancy along the rays, more training
#: frames, the placed anchors' pull, the teacher primitives), most of them as combinations (``a+b``:
#: one short run covers several options); every variant's settings are checked to build.
QUICK = ("superquadric", "gaussian", "rays-placed", "no-prune-split+fit-loss+visible-loss",
         "recipe-frozen1+recipe-balanced+recipe-offset+recipe-render+recipe-eps1+recipe-tau05+recipe-lr8",
         "recipe-rayocc+recipe-frames1000+recipe-pull+recipe-teacher01")


def test_every_variant_builds_and_the_quick_set_covers_every_option():
    from argparse import Namespace
    from pathlib import Path

    from benchmarks.bench_train import VARIANTS, variant_config

    args = Namespace(quick=True, data=Path("data"), val_frames=1, steps=2, val_every=1, ckpt_every=1)
    for name in VARIANTS:
        variant_config(name, args)
    keys = lambda d, pre="": {k2 for k, v in d.items() for k2 in (keys(v, pre + k + ".") if isinstance(v, dict) else {pre + k})}  # noqa: E731
    every = set().union(*(keys(VARIANTS[n]) for n in VARIANTS)) - {"seed"}  # a seed has no code path of its own
    assert every == set().union(*(keys(VARIANTS[part]) for n in QUICK for part in n.split("+")))
    for name in QUICK:  # a combination keeps every part's options
        cfg = variant_config(name, args).to_dict()
        for part in name.split("+"):
            ok = variant_config(part, args).to_dict()
            for key in keys(VARIANTS[part]) - {"model.preset"}:  # resolved into the model's tables
                a, b = cfg, ok
                for k in key.split("."):
                    a, b = a[k], b[k]
                assert a == b, (name, part, key)


def test_a_combination_merges_its_parts_and_unknown_names_are_refused(tmp_path):
    import pytest

    from benchmarks.bench_train import main, variant_settings

    both = variant_settings("recipe-offset+recipe-pull")
    assert both["model"]["ray_head"]["offset"] is True and both["model"]["anchors"]["placed_pull"] == 1.0
    with pytest.raises(SystemExit):
        main(["--quick", "--no-write", "--variants", "recipe-offset+no-such", "--runs", str(tmp_path)])


def test_bench_train_quick_runs_variants_and_resumes(tmp_path):
    from benchmarks.bench_train import VARIANTS, main

    args = ["--quick", "--steps", "2", "--val-every", "2", "--ckpt-every", "2", "--val-frames", "1", "--no-write", "--variants", ",".join(QUICK),
            "--runs", str(tmp_path / "runs"), "--data", str(tmp_path / "data"), "--results", str(tmp_path / "res")]
    res = main(args)
    names = [r[0] for r in res["rows"]]
    order = [n for n in VARIANTS if n in QUICK] + [n for n in QUICK if n not in VARIANTS]  # combinations after
    assert names[:-1] == order and names[-1].startswith("voxel prior")  # untrained variants are not shown
    for row in res["rows"][:-1]:
        assert row[1] == "2" and row[4] == "yes" and row[5] != "—" and row[6] != "—"
        assert row[11] != "—" and row[13] != "—"  # visible mIoU, mIoU with mean-colour images
        assert row[14] == "—"  # the next frame's images: the quick validation split has one frame
        assert all(v != "—" for v in row[15:19])  # the layout-shift split, its mean-colour and next frame's images
    state = json.loads((tmp_path / "runs" / "gaussian" / "bench_state.json").read_text())
    assert state["done"] and state["eval"]["frames"] == 1
    assert 0 <= state["eval"]["miou_mean_colour"] <= 1 and 0 < state["eval"]["visible"]["share"] < 1
    assert state["eval"]["shift"]["frames"] == 2 and 0 <= state["eval"]["shift"]["miou_other_frame"] <= 1
    result = json.loads((tmp_path / "res" / "gaussian.json").read_text())
    assert result["steps"] == 2 and result["eval"]["frames"] == 1 and result["curve"]["val"]
    assert (tmp_path / "res" / "prior.json").exists()
    from argparse import Namespace

    from benchmarks.bench_train import bev_figure

    bev = bev_figure(Namespace(runs=tmp_path / "runs"), ["gaussian", "no-such-run"], tmp_path / "bev.png", split="shift")
    assert bev is not None and bev.stat().st_size > 0  # a layout-shift frame's ground truth beside the prediction
    # more steps: finished runs continue from their checkpoints (two of them here; the others are shown at step 2)
    on = ("gaussian", QUICK[-1])
    again = main([*args[:args.index("--variants")], "--variants", ",".join(on), *args[args.index("--variants") + 2:],
                  "--steps", "3"])
    steps = {r[0]: r[1] for r in again["rows"][:-1]}
    assert all(steps[n] == "3" for n in on) and all(v == "2" for n, v in steps.items() if n not in on), steps
    assert "bench_train:start" in again["markdown"]


def test_bench_train_stop_step_ends_inside_the_schedule(tmp_path):
    from benchmarks.bench_train import main

    args = ["--quick", "--variants", "gaussian", "--steps", "3", "--stop-step", "2", "--val-every", "1",
            "--val-frames", "1", "--no-write", "--runs", str(tmp_path / "runs"), "--data", str(tmp_path / "data"),
            "--results", str(tmp_path / "res")]
    row = main(args)["rows"][0]
    assert row[0] == "gaussian" and row[1] == "2" and row[4] == "yes"
    result = json.loads((tmp_path / "res" / "gaussian.json").read_text())
    assert result["steps"] == 3 and result["stop_step"] == 2 and result["step"] == 2


def test_bench_train_a_shorter_result_is_shown_unfinished_and_trains_on(tmp_path):
    from benchmarks.bench_train import main

    common = ["--quick", "--steps", "3", "--val-every", "1", "--val-frames", "1", "--no-write",
              "--runs", str(tmp_path / "runs"), "--data", str(tmp_path / "data"), "--results", str(tmp_path / "res")]
    main(common + ["--variants", "gaussian", "--stop-step", "1"])
    shown = main(common + ["--variants", "", "--stop-step", "3"])  # the report alone: nothing trains
    row = shown["rows"][0]
    assert row[0] == "gaussian" and row[1] == "1" and row[4] == "no" and row[6] != "—"
    assert "| step | gaussian |" in shown["markdown"] and "| 1 | " in shown["markdown"]
    on = main(common + ["--variants", "gaussian", "--stop-step", "3"])["rows"][0]  # continues from step 1
    assert on[1] == "3" and on[4] == "yes"
    result = json.loads((tmp_path / "res" / "gaussian.json").read_text())
    assert result["step"] == 3 and [s for s, _, _ in result["curve"]["val"]] == [1, 2, 3]
