"""Train the tiny QuadricFormer for a few steps from Python, then evaluate it.

    python examples/03_train_and_eval.py out/ex03                 # 50 steps on the synthetic dataset
    python examples/03_train_and_eval.py out/ex03 --steps 4000    # the tiny preset's full schedule

Uses (and on first use generates) the synthetic dataset in ``--data`` (200 train, 50 val frames);
``--small`` shrinks network, grid and data to a size that runs in seconds. Running it again on
the same folder continues the run from its last checkpoint. Prints the validation IoU / mIoU
and the inference latency; the run folder holds checkpoints, ``metrics.jsonl`` and TensorBoard logs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

SMALL_MODEL = {"image_size": [48, 96], "dim": 16, "ffn_dim": 32, "blocks": 1, "neck": {"channels": 16},
               "anchors": {"num": 40}, "attention": {"groups": 2}, "prune_split": {"k": 6, "extra_blocks": 1},
               "grid": {"origin": [-12.0, -12.0, -5.0], "voxel_size": [0.5, 0.5, 0.5], "shape": [48, 48, 16]}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="run folder")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--data", type=Path, default=Path("data/synth"), help="synthetic dataset root")
    parser.add_argument("--small", action="store_true", help="a micro network on a 24 x 24 m grid, 4 + 2 frames")
    args = parser.parse_args(argv)

    from quadtk.ops import set_threads
    from quadtk.train import TrainConfig, evaluate_checkpoint, train

    set_threads(None)  # QUADTK_THREADS, or all cores
    model = {"preset": "tiny", **(SMALL_MODEL if args.small else {})}
    data = {"synth_root": str(args.data), **({"synth_train": 4, "synth_val": 2} if args.small else {})}
    cfg = TrainConfig.from_dict({"model": model, "data": data, "steps": args.steps, "val_every": 0,
                                 "ckpt_every": 25, "optim": {"warmup": min(500, args.steps // 5 + 1)}})
    result = train(cfg, args.out, on_step=lambda r: print(f"\rstep {r['step']}/{r['steps']} loss {r['loss']:.3f}", end=""))
    print()
    res = evaluate_checkpoint(args.out / "checkpoints" / "last.pt").result  # the run's validation frames
    print(f"step {result.step}: val IoU {res.metrics.iou:.4f} mIoU {res.metrics.miou:.4f} "
          f"({res.frames} frames, {res.latency_s:.3f} s/frame)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
