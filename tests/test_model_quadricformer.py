"""The whole network on CPU: shapes, batch independence, gradients, state dicts, overfitting."""

import math

import pytest
import torch

from quadtk import GridSpec
from quadtk.core import quat_to_matrix
from quadtk.data.cameras import nuscenes_rig
from quadtk.model import QuadricFormer, from_overrides

GRID = GridSpec.surroundocc().crop((76, 76, 0), (48, 48, 16))  # 24 x 24 m around the car
H, W = 48, 96


def micro(shape="superquadric", **over):
    """The paper's recipe on the tiny network (``tiny-paper``) shrunk further so that a test step takes a fraction of a second."""
    d = {"preset": "tiny-paper", "shape": shape, "image_size": [H, W], "dim": 16, "ffn_dim": 32, "blocks": 1,
         "neck": {"channels": 16}, "anchors": {"num": 40, "scale": 1.0}, "attention": {"groups": 2},
         "prune_split": {"k": 6, "extra_blocks": 1}, "grid": GRID.to_dict()}
    d.update(over)
    return from_overrides(d)


def rig_inputs(B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    l2i = torch.stack([torch.as_tensor(c.lidar2img, dtype=torch.float32) for c in nuscenes_rig(H, W)])
    return torch.randn(B, 6, 3, H, W, generator=g), l2i.expand(B, 6, 4, 4).clone()


def random_labels(B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    labels = torch.full((B, *GRID.shape), 17, dtype=torch.long)
    labels[:, :, :, :4] = 11  # a road
    labels[:, 20:26, 10:14, 4:7] = 4  # a car
    labels[:, ::7, ::5, 9] = torch.randint(1, 17, labels[:, ::7, ::5, 9].shape, generator=g)
    return labels


@pytest.mark.parametrize("shape", ["superquadric", "gaussian"])
def test_shapes_end_to_end_with_batch_two(shape):
    torch.manual_seed(0)
    model = QuadricFormer(micro(shape)).eval()
    images, l2i = rig_inputs(2)
    out = model(images, l2i)
    assert len(out.layers) == 2 and out.prune_split is not None
    sq = out.final
    assert sq.means.shape == (2, 40, 3) and sq.semantics.shape == (2, 40, 17)
    sq.validate()
    if shape == "gaussian":
        assert (sq.eps1 == 1).all() and (sq.eps2 == 1).all()
    sq2, occ = model.predict(images, l2i)
    assert occ.probs.shape == (2, 18, *GRID.shape)
    torch.testing.assert_close(occ.probs.sum(1), torch.ones(2, *GRID.shape))


def test_every_parameter_of_the_gaussian_model_gets_a_gradient():
    # data-parallel training needs every parameter in the graph; the Gaussian shape has no exponents
    torch.manual_seed(0)
    model = QuadricFormer(micro("gaussian"))
    assert not hasattr(model.anchors, "eps") and "anchors.eps" not in model.state_dict()
    images, l2i = rig_inputs(1)
    model.loss(model(images, l2i), random_labels(1))["loss"].backward()
    assert [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None] == []
    older = {**model.state_dict(), "anchors.eps": torch.zeros(40, 2)}  # a Gaussian state dict that stored them
    model.load_state_dict(older)
    sq = QuadricFormer(micro("superquadric"))
    with pytest.raises(RuntimeError, match="anchors.eps"):
        sq.load_state_dict({k: v for k, v in sq.state_dict().items() if k != "anchors.eps"})


def test_batch_of_two_equals_each_sample_alone():
    torch.manual_seed(1)
    model = QuadricFormer(micro()).eval()
    images, l2i = rig_inputs(2, seed=1)
    l2i[1, :, :3, 3] += torch.tensor([5.0, 0.0, 0.0])  # the second scene's cameras differ too
    both = model(images, l2i)
    for b in range(2):
        one = model(images[b : b + 1], l2i[b : b + 1])
        for layer_both, layer_one in zip(both.layers, one.layers):
            for k, v in layer_one.tensors().items():
                torch.testing.assert_close(getattr(layer_both, k)[b : b + 1], v, rtol=1e-5, atol=1e-5)
        assert torch.equal(both.prune_split[0][b : b + 1], one.prune_split[0])


def test_gradients_reach_every_part_and_stay_finite_over_20_steps():
    torch.manual_seed(2)
    model = QuadricFormer(micro())
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for step in range(20):
        images, l2i = rig_inputs(2, seed=step)
        loss = model.loss(model(images, l2i), random_labels(2, seed=step))["loss"]
        opt.zero_grad()
        loss.backward()
        assert math.isfinite(loss.item())
        for name, p in model.named_parameters():
            if p.requires_grad:
                assert p.grad is not None and torch.isfinite(p.grad).all(), name
        if step == 0:
            parts = {"backbone": model.backbone, "anchors": model.anchors, "neck": model.neck,
                     **{f"block{i}": b for i, b in enumerate(model.blocks)}}
            for part, module in parts.items():
                assert sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None) > 0, part
            for i, b in enumerate(model.blocks):
                for sub in ("attn", "sparse", "refine", "embed"):
                    g = sum(float(p.grad.abs().sum()) for p in getattr(b, sub).parameters())
                    assert g > 0, f"block{i}.{sub}"
        opt.step()


@pytest.mark.parametrize("shape", ["superquadric", "gaussian"])
def test_every_parameter_takes_part_in_the_graph(shape):
    """What distributed training needs (DDP waits for every parameter's gradient): one loss reaches
    every trainable parameter, for each shape."""
    torch.manual_seed(4)
    model = QuadricFormer(micro(shape))
    images, l2i = rig_inputs(1)
    model.loss(model(images, l2i), random_labels(1))["loss"].backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing


@pytest.mark.parametrize("shape", ["superquadric", "gaussian"])
def test_residual_refine_starts_as_the_identity_and_learns(shape):
    torch.manual_seed(3)
    model = QuadricFormer(micro(shape, refine={"residual": True}, prune_split={"k": 0}))
    images, l2i = rig_inputs(1)
    out = model(images, l2i)
    start, _ = model.anchors(1)
    for sq in out.layers:  # every block passes the anchors through (up to deactivate's clamps)
        for name, t in sq.tensors().items():
            torch.testing.assert_close(t, start.tensors()[name], atol=2e-3, rtol=1e-3, msg=name)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for step in range(3):
        out = model(*rig_inputs(1, seed=step))
        loss = model.loss(out, random_labels(1, seed=step))["loss"]
        opt.zero_grad()
        loss.backward()
        for name, p in model.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
        opt.step()
    moved = model(images, l2i).final.means - start.means
    assert moved.abs().max() > 0  # the blocks have started to refine


def test_state_dict_round_trip_without_native_handles():
    torch.manual_seed(3)
    a = QuadricFormer(micro()).eval()
    b = QuadricFormer(micro(), pretrained=False).eval()
    missing, unexpected = b.load_state_dict(a.state_dict())
    assert not missing and not unexpected
    images, l2i = rig_inputs(1)
    torch.testing.assert_close(a(images, l2i).final.means, b(images, l2i).final.means)
    assert not any("spconv" in k for k in a.state_dict())


def test_anchors_from_a_primitives_file(tmp_path):
    from quadtk import Superquadrics
    from quadtk.io import save_primitives

    sq = Superquadrics.create([[0.0, 0.0, -3.0], [4.0, 2.0, -2.0], [-5.0, 3.0, -1.0]], [[2.0, 1.0, 0.5], [0.5, 0.5, 1.0], [1.0, 1.0, 1.0]],
                              semantics=[11, 4, 15], opacity=0.9)
    path = save_primitives(tmp_path / "p.safetensors", sq, GRID)
    same = QuadricFormer(micro(anchors={"init": "file", "file": str(path), "num": 0}))
    assert same.num_primitives == 3
    got, _ = same.anchors(1)
    torch.testing.assert_close(got.means, sq.means, atol=1e-3, rtol=0)
    torch.testing.assert_close(got.scales, sq.scales, atol=1e-3, rtol=0)
    more = QuadricFormer(micro(anchors={"init": "file", "file": str(path), "num": 7}))
    assert more.num_primitives == 7


def test_wrong_inputs_are_clear_errors():
    model = QuadricFormer(micro())
    images, l2i = rig_inputs(1)
    with pytest.raises(ValueError, match="cameras"):
        model(images[:, :4], l2i[:, :4])
    with pytest.raises(ValueError, match=r"lidar2img \(B, N, 4, 4\)"):
        model(images, l2i[..., :3, :])


@pytest.fixture(scope="module")
def one_frame(tmp_path_factory):
    """One synthetic frame on the 24 x 24 m grid: (images, lidar2img, labels) at the micro size."""
    from quadtk.data import OccupancyDataset, SynthConfig, collate_occupancy, generate_dataset
    from quadtk.data.transforms import IMAGENET, ImageAugConfig, MultiViewTransform

    root = tmp_path_factory.mktemp("one_frame")
    generate_dataset(root, SynthConfig(scenes=1, seed=3, resolution=(48, 84), grid=GRID))
    ds = OccupancyDataset(root / "synth_infos_train.pkl",
                          transform=MultiViewTransform(ImageAugConfig(size=(H, W), normalize=IMAGENET)))
    b = collate_occupancy([ds[0]])
    return b["images"], b["lidar2img"], b["labels"]


@pytest.mark.parametrize("shape", ["superquadric", "gaussian"])
def test_one_frame_is_overfitted(one_frame, shape):
    """A fixed 100 steps from a fixed seed: CPU training is bit-reproducible for a thread count
    (conftest: 2 threads, 1 under ``make test``'s two workers), so the scores are the same every
    run. Measured on the 2-core AMD EPYC (2026-12-25, the mixture kernels of 3a5bc81),
    superquadric / Gaussian: 1 thread loss ratio 0.213 / 0.208, IoU 0.550 / 0.634; 2 threads
    0.184 / 0.231, IoU 0.614 / 0.588. The
    thresholds (0.25, 0.5) leave a margin for other CPUs and builds."""
    from quadtk.metrics import occupancy_metrics

    images, l2i, labels = one_frame
    torch.manual_seed(0)
    model = QuadricFormer(micro(shape, dim=32, ffn_dim=64, anchors={"num": 96, "scale": 1.0}))
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    first = None
    for _ in range(100):
        L = model.loss(model(images, l2i), labels)
        opt.zero_grad()
        L["loss"].backward()
        opt.step()
        first = first if first is not None else L["loss"].item()
    last = L["loss"].item()
    assert last <= 0.25 * first, f"loss {first:.3f} -> {last:.3f} in 100 steps"
    _, occ = model.predict(images, l2i)
    iou = occupancy_metrics(occ.labels(), labels).iou
    assert iou > 0.5, f"IoU {iou:.3f} after 100 steps"


def test_training_steps_are_bit_reproducible_on_the_cpu():
    """Two runs of the same steps give the same bits (same thread count). Advanced indexing
    ``x[idx]`` with repeated indices, whose CPU backward adds with atomics in thread order, made
    them differ in the 6th digit; the model gathers with ``index_select`` instead (docs/design.md §6.6)."""
    images, l2i = rig_inputs(1)
    labels = random_labels(1)

    def run():
        torch.manual_seed(0)
        model = QuadricFormer(micro(dim=32, ffn_dim=64, anchors={"num": 96, "scale": 1.0}))
        opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
        for _ in range(2):
            L = model.loss(model(images, l2i), labels)
            opt.zero_grad()
            L["loss"].backward()
            opt.step()
        return model.state_dict()

    a, b = run(), run()
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differ, f"{len(differ)} tensors differ between two identical runs, e.g. {differ[:3]}"
