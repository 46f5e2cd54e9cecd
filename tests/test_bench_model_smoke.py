"""bench_model --quick runs a shrunken network through both modes and reports every part."""


def test_bench_model_quick_reports_every_part():
    from benchmarks.bench_model import PARTS, main

    res = main(["--quick", "--no-write"])
    infer, train = res["table"]
    assert infer[2] == "infer" and train[2] == "train"
    for row in res["table"]:
        assert not any(cell.startswith("stopped") for cell in row), row
    cols = {p: 5 + i for i, p in enumerate(PARTS)}
    assert float(train[cols["backward"]]) > 0 and float(train[cols["loss"]]) > 0
    assert infer[cols["backward"]] == "—"
    assert "bench_model:start" in res["markdown"] and "parameters: backbone" in res["markdown"]
