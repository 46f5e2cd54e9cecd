"""The ``quadtk fit`` command (cli/fit.py): outputs, errors, dataset mode, real formats, --help."""

import json
import os
import typing

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from quadtk import GridSpec, superquadric_mixture
from quadtk.fit import FitConfig, fit
from quadtk.io import OccupancyGrid, load_grid, load_primitives

from .known_scene import GRID, grid_file, known_scene


def _app():
    from quadtk_cli.main import app

    return app


def test_cli_fit_writes_outputs_and_refuses_to_overwrite(tmp_path):
    _, labels = known_scene()
    src = grid_file(tmp_path / "scene.npz", labels)
    out = tmp_path / "out"
    args = ["fit", str(src), "--out", str(out), "-p", "8", "--iters", "20", "--scale-max", "4", "--quiet"]
    runner = CliRunner()
    res = runner.invoke(_app(), args + ["--save-prediction"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["primitives"] == 8 and metrics["iterations"] == 20 and 0 < metrics["iou"] <= 1
    assert set(metrics["per_class_iou"]) >= {"car", "manmade"}
    sq, grid, info = load_primitives(out / "primitives.safetensors")
    assert grid == GRID and sq.num_primitives == 8 and info["extra"]["metrics"]["iterations"] == 20
    assert load_grid(out / "prediction.npz").labels.shape == GRID.shape
    before = (out / "metrics.json").read_bytes()
    res = runner.invoke(_app(), args)
    assert res.exit_code == 1 and "exists" in res.output and len(res.output.strip().splitlines()) == 1
    assert (out / "metrics.json").read_bytes() == before
    assert runner.invoke(_app(), args + ["--force"]).exit_code == 0


def test_cli_fit_bad_input(tmp_path):
    runner = CliRunner()
    (tmp_path / "junk.npy").write_bytes(b"not numpy at all")
    for args, code in [
        (["fit", str(tmp_path / "missing.npy")], 1),
        (["fit", str(tmp_path / "junk.npy")], 1),
        (["fit", "--shape", "blob"], 2),
        (["fit", "--config", str(tmp_path / "nope.toml")], 2),
        (["fit", "--iters", "-1"], 2),
        (["fit", "--threads", "-2"], 2),
        (["fit", "--scale-min", "20"], 2),
    ]:
        res = runner.invoke(_app(), args + ["--out", str(tmp_path / "o"), "--quiet"])
        assert res.exit_code == code, (args, res.output)
        assert res.output.startswith("error:") and len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "o").exists()


def test_cli_dataset_mode_resumes_shards_and_reports_failures(tmp_path):
    _, labels = known_scene()
    data = tmp_path / "grids"
    data.mkdir()
    for name in ("a", "b"):
        grid_file(data / f"{name}.npz", labels)
    (data / "c.npy").write_bytes(b"corrupt")
    out = tmp_path / "fits"
    runner = CliRunner()
    base = ["fit", str(data), "--out", str(out), "-p", "6", "--iters", "5", "--scale-max", "4"]
    res = runner.invoke(_app(), base)
    assert res.exit_code == 1, res.output  # one frame failed
    assert "2 fitted" in res.output and "1 failed" in res.output and "over the 2 fitted: mean IoU" in res.output
    assert (out / "a" / "metrics.json").exists() and (out / "b" / "metrics.json").exists()
    assert "c:" in (out / "failures.log").read_text()
    res = runner.invoke(_app(), base + ["--shard", "0/2"])
    assert "already done" in res.output and "0 fitted" in res.output
    assert "nan" not in res.output and "mean" not in res.output  # no frame fitted now: no mean
    res = runner.invoke(_app(), base + ["--shard", "3/2"])
    assert res.exit_code == 2 and "shard" in res.output


def test_cli_fits_surroundocc_and_occ3d_files(tmp_path):
    """The real formats end to end: SurroundOcc rows and Occ3D labels.npz with its camera mask."""
    _, labels = known_scene()
    runner = CliRunner()
    # SurroundOcc: (M, 4) rows on the SurroundOcc grid; put the known scene near the ego
    full = np.full((200, 200, 16), 17, np.uint8)
    full[84:116, 84:116, 2:14] = labels.numpy()
    np.save(tmp_path / "frame.npy", OccupancyGrid(full, GridSpec.surroundocc()).to_sparse())
    out = tmp_path / "so"
    res = runner.invoke(_app(), ["fit", str(tmp_path / "frame.npy"), "--out", str(out), "-p", "8", "--iters", "3",
                                 "--quiet", "--save-prediction"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["format"] == "surroundocc" and m["grid"]["shape"] == [200, 200, 16]
    assert (out / "prediction.npy").exists()
    # Occ3D: semantics + masks; voxels outside the camera mask do not count
    sem = np.full((200, 200, 16), 17, np.uint8)
    sem[84:116, 84:116, 2:14] = labels.numpy()
    cam = np.ones_like(sem)
    cam[:, :100] = 0
    occ3d = tmp_path / "gts" / "scene-0001" / "tok" / "labels.npz"
    occ3d.parent.mkdir(parents=True)
    np.savez_compressed(occ3d, semantics=sem, mask_lidar=np.ones_like(sem), mask_camera=cam)
    out = tmp_path / "o3"
    res = runner.invoke(_app(), ["fit", str(occ3d), "--out", str(out), "-p", "8", "--iters", "3", "--quiet"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["format"] == "occ3d" and m["grid"]["voxel_size"] == [0.4, 0.4, 0.4]
    # the camera mask is honoured by the metric: only voxels inside it are counted
    g = load_grid(occ3d)
    assert g.mask is not None and g.mask.mean() == 0.5
    res = fit(g.labels, g.grid, FitConfig(primitives=8, eval_every=1, optim={"iters": 2}), valid=g.mask)
    assert int(res.metrics.confusion.sum()) == int((g.mask & (g.labels != 0)).sum())


def test_cli_fit_help_states_the_config_defaults():
    import re
    import typing

    from quadtk_cli.fit import fit_command

    cfg = FitConfig()
    hints = typing.get_type_hints(fit_command, include_extras=True)
    helps = {name: a.__metadata__[0].help for name, a in hints.items()
             if hasattr(a, "__metadata__") and getattr(a.__metadata__[0], "help", None)}
    settings = {"primitives": cfg.primitives, "iters": cfg.optim.iters, "seed": cfg.seed,
                "scale_min": cfg.ranges.scale_min, "scale_max": cfg.ranges.scale_max}
    for name, value in settings.items():
        m = re.search(r"default ([0-9.]+)", helps[name])
        assert m and float(m.group(1)) == float(value), (name, helps[name])
    assert f"{cfg.shape} (default)" in helps["shape"]
    assert f"{cfg.loss.kind} (default" in helps["loss"]
    assert "0 = evaluate the initialisation only" in helps["iters"] and "0 = all cores" in helps["threads"]


@pytest.mark.parametrize("shape", ["superquadric", "gaussian"])
def test_cli_fit_end_to_end_for_each_shape(tmp_path, shape):
    """A file and a dataset folder, for both shapes: the outputs are written and read back, and
    the saved primitives give the saved prediction again."""
    _, labels = known_scene()
    src = grid_file(tmp_path / "scene.npz", labels)
    data = tmp_path / "grids"
    data.mkdir()
    for name in ("a", "b"):
        grid_file(data / f"{name}.npz", labels)
    runner = CliRunner()
    small = ["-p", "6", "--iters", "4", "--scale-max", "4", "--shape", shape, "--quiet"]
    res = runner.invoke(_app(), ["fit", str(src), "--out", str(tmp_path / "one"), "--save-prediction"] + small)
    assert res.exit_code == 0, res.output
    res = runner.invoke(_app(), ["fit", str(data), "--out", str(tmp_path / "many")] + small)
    assert res.exit_code == 0 and "2 fitted" in res.output and "0 failed" in res.output, res.output
    for out in (tmp_path / "one", tmp_path / "many" / "a", tmp_path / "many" / "b"):
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["shape"] == shape and metrics["config"]["shape"] == shape
        assert metrics["primitives"] == 6 and metrics["iterations"] == 4 and metrics["hull_pairs"] > 0
        assert metrics["config"]["optim"]["iters"] == 4 and metrics["config"]["ranges"]["scale_max"] == 4.0
        sq, grid, info = load_primitives(out / "primitives.safetensors")
        assert grid == GRID and sq.num_primitives == 6 and info["shape"] == shape
        assert info["extra"]["metrics"]["hull_pairs"] == metrics["hull_pairs"]
        if shape == "gaussian":
            assert torch.all(sq.eps1 == 1) and torch.all(sq.eps2 == 1)
    pred = load_grid(tmp_path / "one" / "prediction.npz").labels
    sq, _, info = load_primitives(tmp_path / "one" / "primitives.safetensors")
    again = superquadric_mixture(sq, GRID, threshold=info["extra"]["config"]["threshold"]).labels()[0]
    assert np.array_equal(again.numpy(), pred)


def test_cli_fit_zero_iterations_and_all_cores(tmp_path):
    """--iters 0 evaluates the initialisation; --threads 0 uses all cores."""
    _, labels = known_scene()
    src = grid_file(tmp_path / "scene.npz", labels)
    out = tmp_path / "out"
    res = CliRunner().invoke(_app(), ["fit", str(src), "--out", str(out), "-p", "6", "--iters", "0", "--threads", "0",
                                      "--quiet"])
    torch.set_num_threads(int(os.environ["QUADTK_THREADS"]))  # the suite's thread count again
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["iterations"] == 0 and 0 < metrics["iou"] < 1


def test_cli_fit_reads_earlier_flat_config_names_with_a_warning(tmp_path):
    _, labels = known_scene()
    src = grid_file(tmp_path / "scene.npz", labels)
    cfg = tmp_path / "old.toml"
    cfg.write_text("[fit]\niters = 3\nscale_max = 4.0\n")
    res = CliRunner().invoke(_app(), ["fit", str(src), "--out", str(tmp_path / "o"), "-p", "6", "--config", str(cfg),
                                      "--quiet"])
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    assert f"warning: {cfg}: fit setting 'iters' is now 'optim.iters'" in lines
    assert f"warning: {cfg}: fit setting 'scale_max' is now 'ranges.scale_max'" in lines
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["iterations"] == 3 and m["config"]["ranges"]["scale_max"] == 4.0


#: What each layer of ``quadtk fit`` sets: the settings file, the options on the command line.
FIT_LAYERS = {
    "file": {"primitives": 300, "optim.iters": 7, "loss.kind": "head", "ranges.scale_max": 6.0, "seed": 4},
    "options": {"primitives": 50, "optim.iters": 0, "seed": 0},
}


@pytest.mark.parametrize("layers", [(), ("file",), ("options",), ("file", "options")],
                         ids=lambda c: "+".join(c) or "defaults")
def test_cli_fit_settings_come_from_the_highest_layer_that_sets_them(layers, tmp_path, monkeypatch):
    """Options over the --config file over the defaults, key by key; --print-config shows the
    result without reading the grid or writing anything (0 given as an option is a value)."""
    (tmp_path / "fit.toml").write_text('[fit]\nprimitives = 300\nseed = 4\n[fit.optim]\niters = 7\n[fit.loss]\n'
                                       'kind = "head"\n[fit.ranges]\nscale_max = 6.0\n')
    args = ["fit", str(tmp_path / "scene.npz"), "--print-config"]
    if "file" in layers:
        args += ["--config", str(tmp_path / "fit.toml")]
    if "options" in layers:
        args += ["-p", "50", "--iters", "0", "--seed", "0"]
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(_app(), args)
    assert res.exit_code == 0, res.output
    expected = {}
    for name in ("file", "options"):
        if name in layers:
            expected.update(FIT_LAYERS[name])
    assert json.loads(res.stdout) == FitConfig().updated(expected).to_dict()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.toml"]  # no out/, the (missing) grid not read


def test_cli_fit_help_says_which_wins():
    from quadtk_cli.fit import HELP, fit_command

    assert "options given here win over the --config file, the file over the defaults" in HELP
    hints = typing.get_type_hints(fit_command, include_extras=True)
    assert "under the options given here" in hints["config"].__metadata__[0].help


@pytest.mark.parametrize("args", [["--seed", "-1"], ["-p", "0"], ["-p", "-4"], ["--voxel-size", "0"],
                                  ["--voxel-size", "-0.5"], ["--origin", "0,0"], ["--scale-max", "0"],
                                  ["--device", "gpu"]])
def test_cli_fit_bad_numbers_exit_2_before_reading_the_grid(args, tmp_path):
    np.save(tmp_path / "dense.npy", np.full((4, 4, 4), 17, np.uint8))
    res = CliRunner().invoke(_app(), ["fit", str(tmp_path / "dense.npy"), "--out", str(tmp_path / "o"), "--quiet",
                                      *args])
    assert res.exit_code == 2, res.output
    assert res.output.startswith("error:") and len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("preset", [None, "ACTIVE"])
def test_fitter_processes_let_idle_openmp_workers_sleep_unless_told_otherwise(preset):
    """``quadtk fit`` and ``teachers`` set OMP_WAIT_POLICY=PASSIVE before torch loads (spinning
    torch workers take cores from Taichi's threads); a policy in the environment wins, and once
    torch is imported nothing changes (the policy is read when OpenMP starts)."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import os, sys; import quadtk_cli._common as c; c.fitter_process(); a = os.environ.get('OMP_WAIT_POLICY');"
            "os.environ.pop('OMP_WAIT_POLICY', None) if a == 'PASSIVE' else None; import torch; c.fitter_process();"
            "print(a, os.environ.get('OMP_WAIT_POLICY'))")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if preset:
        env["OMP_WAIT_POLICY"] = preset
    cli_parent = Path(__file__).resolve().parents[1]
    loader = (f"import importlib.util, sys; s = importlib.util.spec_from_file_location('quadtk_cli', "
              f"{str(cli_parent / 'cli' / '__init__.py')!r}, submodule_search_locations=[{str(cli_parent / 'cli')!r}]);"
              "m = importlib.util.module_from_spec(s); sys.modules['quadtk_cli'] = m; s.loader.exec_module(m);")
    out = subprocess.run([sys.executable, "-c", loader + code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    before, after = out.stdout.split()
    if preset:
        assert (before, after) == (preset, preset)
    else:  # set while torch was absent; unset and left alone once torch is loaded
        assert (before, after) == ("PASSIVE", "None")
