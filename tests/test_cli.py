"""The ``quadtk`` command (cli/): export and render with good and bad inputs, and how a command's
errors are reported (one ``error:`` line, exit codes, ``--debug`` / ``QUADTK_DEBUG``)."""

from __future__ import annotations

import traceback

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from quadtk.core import GridSpec, Superquadrics
from quadtk.io import OccupancyGrid, save_grid, write_primitives_json

o3d = pytest.importorskip("open3d")

GRID = GridSpec((-4.0, -4.0, -1.0), 0.5, (16, 16, 4))


def _quadtk(*args, env: dict | None = None):
    from quadtk_cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args], env=env)


def _one_error_line(res) -> str:
    """The single ``error:`` line a failed command printed on stderr (and no traceback anywhere)."""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.output
    return lines[0]


def _prims(P: int = 2) -> Superquadrics:
    """``P`` box-like superquadrics in a row along x, classes 4 (car) and 16 (vegetation) in turn."""
    return Superquadrics.create(
        means=[[-2.0 + 4.0 * i, 0.0, 0.0] for i in range(P)], scales=[[1.5, 1.5, 1.0]] * P,
        eps1=0.1, eps2=0.1, semantics=[4 if i % 2 == 0 else 16 for i in range(P)], dtype=torch.float64,
    )


def _grid_file(path):
    lab = np.full(GRID.shape, 17, np.uint8)
    lab[2, 3, 1] = 4
    return save_grid(path, OccupancyGrid(lab, GRID), format="dense")


# ---------------------------------------------------------------------------------------
# quadtk export
# ---------------------------------------------------------------------------------------


def test_export_primitives_and_grid(tmp_path):
    src = write_primitives_json(_prims(3), tmp_path / "p.json")
    res = _quadtk("export", src, "--format", "glb", "--out", tmp_path / "s.glb", "--resolution", "16")
    assert res.exit_code == 0 and res.output.strip() == f"wrote {tmp_path / 's.glb'}", res.output
    assert len(o3d.io.read_triangle_mesh(str(tmp_path / "s.glb")).triangles) == 3 * 2 * 16 * 7
    res = _quadtk("export", src, "--out", tmp_path / "s.glb")
    assert res.exit_code == 1 and "exists" in _one_error_line(res)
    res = _quadtk("export", src, "--out", tmp_path / "s.glb", "--force", "--per-primitive")
    assert res.exit_code == 0, res.output
    res = _quadtk("export", src, "--out", tmp_path / "copy.json")
    assert res.exit_code == 0 and (tmp_path / "copy.json").is_file()
    grid = _grid_file(tmp_path / "g.npz")
    res = _quadtk("export", grid, "--out", tmp_path / "g.ply")
    assert res.exit_code == 0 and len(o3d.io.read_triangle_mesh(str(tmp_path / "g.ply")).triangles) == 12
    res = _quadtk("export", grid, "--points", "--out", tmp_path / "pts.ply")
    assert res.exit_code == 0 and len(o3d.io.read_point_cloud(str(tmp_path / "pts.ply")).points) == 1


@pytest.mark.parametrize("args,needle", [
    (["{tmp}/nope.json", "--out", "{tmp}/a.ply"], "does not exist"),
    (["{tmp}/bad.json", "--out", "{tmp}/a.ply"], "bad.json is not valid JSON"),
    (["{tmp}/bad.npy", "--out", "{tmp}/a.ply"], "unreadable or corrupt .npy"),
    (["{tmp}/ok.json", "--out", "{tmp}/a.stl"], "unsupported mesh format"),
    (["{tmp}/ok.json", "--out", "{tmp}/a.ply", "--points"], "--points is for voxel grids"),
    (["{tmp}/grid.npz", "--out", "{tmp}/a.ply", "--per-primitive"], "--per-primitive is for superquadrics"),
    (["{tmp}/grid.npz", "--out", "{tmp}/a.json"], "JSON export is for superquadrics"),
    (["{tmp}/ok.json", "--out", "{tmp}/no_such_dir/a.ply"], "does not exist"),
])
def test_export_user_errors_are_one_line(tmp_path, args, needle):
    (tmp_path / "bad.json").write_text("{oops")
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    write_primitives_json(_prims(), tmp_path / "ok.json")
    _grid_file(tmp_path / "grid.npz")
    before = sorted(tmp_path.iterdir())
    res = _quadtk("export", *[a.format(tmp=tmp_path) for a in args])
    assert res.exit_code == 1
    line = _one_error_line(res)
    assert needle in line and "--debug" not in line, line  # a user error is its message alone
    assert sorted(tmp_path.iterdir()) == before  # nothing written, no temporary file left


def test_an_existing_output_is_kept_and_the_error_names_force(tmp_path):
    from quadtk.io.atomic import atomic_path

    src = write_primitives_json(_prims(), tmp_path / "p.json")
    out = tmp_path / "p.ply"
    assert _quadtk("export", src, "--out", out).exit_code == 0
    before = out.read_bytes()
    res = _quadtk("export", src, "--out", out)
    assert res.exit_code == 1 and _one_error_line(res) == f"error: {out} exists; use --force to replace it"
    assert out.read_bytes() == before
    assert _quadtk("export", src, "--out", out, "--force").exit_code == 0
    with pytest.raises(FileExistsError) as refused, atomic_path(out):
        pass
    assert str(refused.value) == f"{out} exists (use overwrite=True to replace it)"  # names no command-line option


# ---------------------------------------------------------------------------------------
# quadtk render / view
# ---------------------------------------------------------------------------------------


def test_render_good_inputs(renderer, tmp_path):
    src = write_primitives_json(_prims(), tmp_path / "prims.json", grid=GRID)
    out = tmp_path / "pic.png"
    res = _quadtk("render", src, "--out", out, "--width", "160", "--height", "120")
    assert res.exit_code == 0 and res.output.strip() == f"wrote {out}", res.output
    with Image.open(out) as im:
        assert im.size == (160, 120)
    res = _quadtk("render", src, "--view", "bev", "--out", tmp_path / "bev.png", "--bev-method", "iso")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "bev.png").exists()


def test_render_and_view_errors(tmp_path, monkeypatch):
    res = _quadtk("render", tmp_path / "missing.json", "--out", tmp_path / "x.png")
    assert res.exit_code == 1 and "does not exist" in _one_error_line(res)
    bad = tmp_path / "corrupt.json"
    bad.write_text('{"format": "quadtk.superquadrics", "primitives": [')
    res = _quadtk("render", bad, "--out", tmp_path / "x.png")
    assert res.exit_code == 1 and "not valid JSON" in _one_error_line(res)
    np.save(tmp_path / "g.npy", np.zeros((4, 5), np.float32))  # neither (M, 4) rows nor a 3-D volume
    res = _quadtk("render", tmp_path / "g.npy", "--view", "bev", "--out", tmp_path / "x.png")
    assert res.exit_code == 1 and "3-D" in _one_error_line(res)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    write_primitives_json(_prims(), tmp_path / "p.json")
    res = _quadtk("view", tmp_path / "p.json")
    assert res.exit_code == 2 and "no display" in _one_error_line(res)  # a RenderError: exit code 2
    assert not (tmp_path / "x.png").exists()


# ---------------------------------------------------------------------------------------
# Unexpected errors in any command
# ---------------------------------------------------------------------------------------


def _boom(*args, **kwargs):
    raise RuntimeError("boom\nwith a second line")


#: command line and the library function it calls, made to raise; the input is {tmp}/g.npz
COMMANDS = {
    "export": (["export", "{tmp}/g.npz", "--out", "{tmp}/g.ply"], "quadtk.export.writers.export_file"),
    "render": (["render", "{tmp}/g.npz", "--out", "{tmp}/g.png"], "quadtk.export.render.render_file"),
    "view": (["view", "{tmp}/g.npz"], "quadtk.export.render.view_file"),
    "synth": (["synth", "--out", "{tmp}/synth", "--scenes", "1"], "quadtk.data.synth.generate_dataset"),
    "fit": (["fit", "{tmp}/g.npz", "--out", "{tmp}/fit", "--quiet"], "quadtk.fit.run.fit_one"),
}


def _command(name, tmp_path, monkeypatch) -> list[str]:
    """The command line of ``COMMANDS[name]`` with its library function raising RuntimeError."""
    args, target = COMMANDS[name]
    monkeypatch.setattr(target, _boom)
    _grid_file(tmp_path / "g.npz")
    return [a.format(tmp=tmp_path) for a in args]


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_unexpected_error_is_one_line_without_traceback(name, tmp_path, monkeypatch):
    monkeypatch.delenv("QUADTK_DEBUG", raising=False)
    res = _quadtk(*_command(name, tmp_path, monkeypatch))
    assert res.exit_code == 1
    line = _one_error_line(res)
    assert line.startswith("error: RuntimeError: boom (") and "--debug" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.npz"]  # no output, partial or whole


@pytest.mark.parametrize("how", ["--debug", "QUADTK_DEBUG=1"])
@pytest.mark.parametrize("name", ["export", "fit"])
def test_debug_lets_the_traceback_through(name, how, tmp_path, monkeypatch):
    monkeypatch.delenv("QUADTK_DEBUG", raising=False)
    args = _command(name, tmp_path, monkeypatch)
    if how == "--debug":
        res = _quadtk("--debug", *args)
    else:
        res = _quadtk(*args, env={"QUADTK_DEBUG": "1"})
    assert res.exit_code == 1 and isinstance(res.exception, RuntimeError)  # a script prints it and exits 1
    assert "in _boom" in "".join(traceback.format_exception(*res.exc_info)) and "error:" not in res.output


def test_debug_is_off_for_other_values(tmp_path, monkeypatch):
    res = _quadtk(*_command("export", tmp_path, monkeypatch), env={"QUADTK_DEBUG": "0"})
    assert res.exit_code == 1 and "RuntimeError: boom" in _one_error_line(res)


def test_failed_write_leaves_no_partial_file(tmp_path, monkeypatch):
    """A writer that fails half-way (here after writing part of the file) leaves nothing behind."""
    import quadtk.export.writers as W

    def half(mesh, tmp):
        tmp.write_bytes(b"ply\nformat binary_little_endian 1.0\n")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(W, "_write_ply", half)
    src = write_primitives_json(_prims(), tmp_path / "p.json")
    res = _quadtk("export", src, "--out", tmp_path / "p.ply", "--per-primitive")
    assert res.exit_code == 1 and "RuntimeError: disk on fire" in _one_error_line(res)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.json"]


def test_usage_errors_stay_typers(tmp_path):
    res = _quadtk("export")
    assert res.exit_code == 2 and "Missing argument" in res.output
    res = _quadtk("exprt", tmp_path / "x")
    assert res.exit_code == 2 and "No such command" in res.output


# ---------------------------------------------------------------------------------------
# --device cuda without a GPU: one message from every command that takes --device
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("args", [
    ["train", "--device", "cuda", "--out", "{tmp}/run", "--quiet"],
    ["fit", "{tmp}/g.npz", "--device", "cuda", "--out", "{tmp}/fit", "--quiet"],
    ["eval", "{tmp}/run/checkpoints/last.pt", "--device", "cuda", "--quiet"],
    ["predict", "{tmp}/run/checkpoints/last.pt", "{tmp}/infos.pkl", "--device", "cuda", "--out", "{tmp}/pred"],
], ids=lambda a: a[0])
def test_device_cuda_without_a_gpu_is_one_line_and_exit_2(args, tmp_path, monkeypatch):
    """Checked before any work (no input read, no synthetic data, no output folder)."""
    from quadtk.core.device import NO_GPU

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # a GPU machine behaves as this one
    monkeypatch.chdir(tmp_path)
    _grid_file(tmp_path / "g.npz")
    res = _quadtk(*[a.format(tmp=tmp_path) for a in args])
    assert res.exit_code == 2 and _one_error_line(res) == f"error: {NO_GPU}", res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.npz"]


@pytest.mark.parametrize("args,needle", [
    (["export", "{tmp}/ok.json", "--out", "{tmp}/a.ply", "--resolution", "30"], "multiple of 4"),
    (["export", "{tmp}/ok.json", "--out", "{tmp}/a.ply", "--resolution", "0"], "multiple of 4"),
    (["export", "{tmp}/ok.json", "--out", "{tmp}/a.ply", "--resolution", "-8"], "multiple of 4"),
    (["export", "{tmp}/ok.json", "--out", "{tmp}/a.ply", "--min-opacity", "-0.1"], "--min-opacity must be in [0, 1)"),
    (["export", "{tmp}/ok.json", "--out", "{tmp}/a.ply", "--min-opacity", "1"], "--min-opacity must be in [0, 1)"),
    (["render", "{tmp}/ok.json", "--out", "{tmp}/a.png", "--width", "0"], "at least 16x16"),
    (["render", "{tmp}/ok.json", "--out", "{tmp}/a.png", "--height", "-5"], "at least 16x16"),
    (["render", "{tmp}/ok.json", "--out", "{tmp}/a.png", "--resolution", "0"], "multiple of 4"),
    (["view", "{tmp}/ok.json", "--resolution", "-4"], "multiple of 4"),
    (["synth", "--out", "{tmp}/s", "--scenes", "0"], "scenes must be a positive integer"),
    (["synth", "--out", "{tmp}/s", "--seed", "-1"], "seed must be a non-negative integer"),
])
def test_bad_numbers_are_one_line_and_exit_2(args, needle, tmp_path):
    write_primitives_json(_prims(), tmp_path / "ok.json")
    res = _quadtk(*[a.format(tmp=tmp_path) for a in args])
    assert res.exit_code == 2 and needle in _one_error_line(res), res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ok.json"]


def test_zero_min_opacity_keeps_every_primitive(tmp_path):
    src = write_primitives_json(_prims(3).replace(opacity=torch.tensor([[0.01, 0.5, 0.9]], dtype=torch.float64)),
                                tmp_path / "p.json")
    res = _quadtk("export", src, "--out", tmp_path / "all.ply", "--min-opacity", "0", "--resolution", "8")
    assert res.exit_code == 0, res.output
    res = _quadtk("export", src, "--out", tmp_path / "some.ply", "--resolution", "8")
    assert res.exit_code == 0, res.output
    n_all = len(o3d.io.read_triangle_mesh(str(tmp_path / "all.ply")).triangles)
    assert n_all == 3 * 2 * 8 * 3 and len(o3d.io.read_triangle_mesh(str(tmp_path / "some.ply")).triangles) == n_all * 2 // 3
