"""Benchmark of the synthetic dataset generator (``quadtk synth``) and its ray caster.

    QUADTK_THREADS=2 .venv/bin/python -m benchmarks.bench_synth [--frames 20] [--full]

Measures, on the SurroundOcc grid (200x200x16, 0.5 m):

- the ray caster: six 256x448 views of one scene (``raycast`` on ``nuscenes_rig(256, 448)``),
  median of ``--repeats`` calls after a warm-up call (the first call, which builds the Taichi
  kernel, is reported separately);
- one frame's pieces: scene generation (``build_scene``), rendering at the default 224x400,
  JPEG encoding of the six views, writing the SurroundOcc ``.npy``;
- end to end: ``generate_dataset`` of ``--frames`` frames at the default resolution into a
  temporary folder (frames / s and the time a 200 + 50 frame train + val set would take at
  that rate), and with ``--full`` the real 200-frame train + 50-frame val run.

It also saves a 2x3 mosaic of one scene's six 256x448 views (the most open of the first eight
frames of seed 0) with camera names to
``docs/synth_views.png`` and writes the results between ``<!-- bench_synth:start -->`` and
``<!-- bench_synth:end -->`` in ``BENCHMARKS.md`` (re-read right before writing; the rest of
the file is kept). Threads: Taichi uses ``QUADTK_THREADS`` (default 2).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("QUADTK_THREADS", "2")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from quadtk.data.cameras import CAMERA_NAMES, nuscenes_rig  # noqa: E402
from quadtk.data.raycast import raycast  # noqa: E402
from quadtk.data.scenes import build_scene  # noqa: E402
from quadtk.data.synth import SynthConfig, encode_image, generate_dataset, scene_seed  # noqa: E402
from quadtk.io.atomic import atomic_path  # noqa: E402
from quadtk.io.grids import OccupancyGrid, save_grid  # noqa: E402

from benchmarks._report import markers, write_section  # noqa: E402

MARK_START, MARK_END = markers("bench_synth")
#: Display order of the mosaic (nuScenes viewer layout): front row, then back row.
MOSAIC_ORDER = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))


def _timed(fn, *args, **kw):
    t = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t


def mosaic(images: np.ndarray, names=CAMERA_NAMES, gap: int = 4) -> "Image.Image":  # noqa: F821
    """A 2x3 PIL image of six ``uint8 (H, W, 3)`` views with their camera names."""
    from PIL import Image, ImageDraw

    by_name = dict(zip(names, images))
    H, W = images.shape[1:3]
    canvas = Image.new("RGB", (3 * W + 2 * gap, 2 * H + gap), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for r, row in enumerate(MOSAIC_ORDER):
        for c, name in enumerate(row):
            x, y = c * (W + gap), r * (H + gap)
            canvas.paste(Image.fromarray(by_name[name]), (x, y))
            box = draw.textbbox((x + 6, y + 4), name)
            draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(0, 0, 0))
            draw.text((x + 6, y + 4), name, fill=(255, 255, 255))
    return canvas


def bench_render(repeats: int, seed: int = 0) -> dict:
    scene = build_scene(scene_seed(seed, 0))
    cams = nuscenes_rig(256, 448, heading=scene.roads[0].theta)
    out, first = _timed(raycast, scene.labels, scene.grid, cams)
    times = [_timed(raycast, scene.labels, scene.grid, cams)[1] for _ in range(repeats)]
    return {"first_s": first, "median_s": statistics.median(times), "min_s": min(times), "images": out.images}


def pick_mosaic(candidates: int = 8) -> tuple[int, np.ndarray]:
    """The 256x448 views of the most open of frames 0..candidates-1 of seed 0 (fewest pixels
    closer than 4 m, so that a vehicle parked beside the car does not fill the picture)."""
    best = None
    for i in range(candidates):
        scene = build_scene(scene_seed(0, i))
        out = raycast(scene.labels, scene.grid, nuscenes_rig(256, 448, heading=scene.roads[0].theta))
        near = float(np.mean(out.depth < 4.0))
        if best is None or near < best[0]:
            best = (near, i, out.images)
    return best[1], best[2]


def bench_frame_pieces(repeats: int) -> dict:
    cfg = SynthConfig(scenes=1)
    t_scene, t_render, t_jpeg, t_npy = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            scene, dt = _timed(build_scene, scene_seed(1, i))
            t_scene.append(dt)
            cams = nuscenes_rig(*cfg.resolution, heading=scene.roads[0].theta)
            out, dt = _timed(raycast, scene.labels, scene.grid, cams)
            t_render.append(dt)
            _, dt = _timed(lambda: [encode_image(im, "jpg", cfg.jpeg_quality) for im in out.images])
            t_jpeg.append(dt)
            _, dt = _timed(save_grid, Path(tmp) / f"{i}.npy", OccupancyGrid(scene.labels, scene.grid), format="surroundocc")
            t_npy.append(dt)
    med = statistics.median
    return {"scene_s": med(t_scene), "render_s": med(t_render), "jpeg_s": med(t_jpeg), "npy_s": med(t_npy)}


def bench_end_to_end(frames: int, full: bool) -> dict:
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        rep = generate_dataset(Path(tmp) / "small", SynthConfig(scenes=frames, seed=100))
        res["frames"] = frames
        res["seconds"] = rep.seconds
        if full:
            t = time.perf_counter()
            generate_dataset(Path(tmp) / "full", SynthConfig(scenes=200, seed=0, split="train"))
            generate_dataset(Path(tmp) / "full", SynthConfig(scenes=50, seed=1, split="val"))
            res["full_s"] = time.perf_counter() - t
            res["full_bytes"] = sum(p.stat().st_size for p in (Path(tmp) / "full").rglob("*") if p.is_file())
    return res


def section(render: dict, pieces: dict, e2e: dict, threads: int, load_before: str, load_after: str) -> str:
    per_frame = e2e["seconds"] / e2e["frames"]
    lines = [
        MARK_START,
        "## Synthetic dataset (`quadtk synth`, `benchmarks/bench_synth.py`)",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores visible "
        f"(shared with other jobs; load average {load_before} before, {load_after} after), "
        f"Taichi {threads} CPU threads, Python {platform.python_version()}. "
        "SurroundOcc grid 200x200x16; scene seeds from `scene_seed`.",
        "",
        "| what | time |",
        "|---|---|",
        f"| ray cast six 256x448 views of one scene (median; target <= 1 s) | {render['median_s']:.3f} s (min {render['min_s']:.3f} s) |",
        f"| first ray cast in the process (kernel build, offline cache warm or cold) | {render['first_s']:.2f} s |",
        f"| one frame at the default 224x400: scene generation (median; target < 1 s) | {pieces['scene_s']:.3f} s |",
        f"| ... ray cast six views | {pieces['render_s']:.3f} s |",
        f"| ... JPEG-encode six views | {pieces['jpeg_s']:.3f} s |",
        f"| ... write the SurroundOcc `.npy` | {pieces['npy_s']:.3f} s |",
        f"| `generate_dataset`, {e2e['frames']} frames end to end (224x400, JPEG) | {e2e['seconds']:.1f} s = {per_frame:.3f} s / frame |",
        f"| 200 train + 50 val frames, **extrapolated** from that rate (target <= 10 min) | {250 * per_frame / 60:.1f} min |",
    ]
    if "full_s" in e2e:
        lines.append(f"| 200 train + 50 val frames, **measured** (two `generate_dataset` runs) | "
                     f"{e2e['full_s'] / 60:.1f} min, {e2e['full_bytes'] / 2**20:.0f} MiB on disk |")
    lines += ["", "Views of one scene (256x448): `docs/synth_views.png`.", MARK_END]
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20, help="frames of the end-to-end run")
    ap.add_argument("--repeats", type=int, default=5, help="timed ray casts / frames for the medians")
    ap.add_argument("--full", action="store_true", help="also run the real 200 + 50 frame generation")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md or docs/")
    ap.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    args = ap.parse_args(argv)
    threads = int(os.environ["QUADTK_THREADS"])
    load_before = " ".join(Path("/proc/loadavg").read_text().split()[:3]) if Path("/proc/loadavg").exists() else "?"
    render = bench_render(args.repeats)
    print(f"ray cast 6x256x448: median {render['median_s']:.3f} s, first {render['first_s']:.2f} s")
    pieces = bench_frame_pieces(args.repeats)
    print("frame pieces:", {k: round(v, 4) for k, v in pieces.items()})
    e2e = bench_end_to_end(args.frames, args.full)
    print("end to end:", {k: round(v, 2) for k, v in e2e.items()})
    load_after = " ".join(Path("/proc/loadavg").read_text().split()[:3]) if Path("/proc/loadavg").exists() else "?"
    text = section(render, pieces, e2e, threads, load_before, load_after)
    print(text)
    if not args.no_write:
        docs = ROOT / "docs"
        docs.mkdir(exist_ok=True)
        index, views = pick_mosaic()
        with atomic_path(docs / "synth_views.png", overwrite=True) as tmp:
            mosaic(views).save(tmp, format="PNG")
        print(f"docs/synth_views.png: frame {index} of seed 0")
        write_section(args.output, "bench_synth", text)
        print(f"wrote {args.output} and {docs / 'synth_views.png'}")
    return {"render": render, "pieces": pieces, "e2e": e2e}


if __name__ == "__main__":
    main()
