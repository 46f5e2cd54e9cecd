"""The image trunk: shapes, frozen parts, deformable convolution and weights files."""

import pytest
import torch
import torchvision

from quadtk.model.backbone import Neck, ResNetBackbone, WeightsError, load_backbone_weights
from quadtk.model.config import BackboneConfig, NeckConfig


@pytest.mark.parametrize("depth,dcn", [(18, ()), (18, (3, 4))])
def test_pyramid_shapes(depth, dcn):
    bb = ResNetBackbone(BackboneConfig(depth=depth, dcn_stages=dcn, frozen_stages=1))
    neck = Neck(bb.out_channels, NeckConfig(channels=16, extra_levels=1))
    maps = neck(bb(torch.randn(2, 3, 64, 96)))
    assert [tuple(m.shape) for m in maps] == [(2, 16, 8, 12), (2, 16, 4, 6), (2, 16, 2, 3), (2, 16, 1, 2)]


def test_frozen_stages_and_batch_norm():
    bb = ResNetBackbone(BackboneConfig(depth=18, dcn_stages=(), frozen_stages=1, frozen_bn=True))
    assert not any(p.requires_grad for p in bb.conv1.parameters()) and not any(p.requires_grad for p in bb.layer1.parameters())
    assert all(p.requires_grad for p in bb.layer2.parameters())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in bb.modules())


def test_deformable_layer_with_zero_offsets_is_the_convolution_at_half_modulation():
    from quadtk.model.backbone import ModulatedDeformConv2d

    conv = torch.nn.Conv2d(8, 6, 3, stride=2, padding=1, bias=False)
    dcn = ModulatedDeformConv2d(conv)  # zero-initialised offsets; modulation sigmoid(0) = 1/2, as mmcv's
    x = torch.randn(2, 8, 9, 11)
    torch.testing.assert_close(dcn(x), 0.5 * conv(x), rtol=1e-5, atol=1e-5)
    plain = ResNetBackbone(BackboneConfig(depth=18, dcn_stages=(), frozen_stages=0, frozen_bn=True))
    with_dcn = ResNetBackbone(BackboneConfig(depth=18, dcn_stages=(3, 4), frozen_stages=0, frozen_bn=True))
    report = load_backbone_weights(with_dcn, _save(plain.state_dict()), min_match=0.5)
    assert sorted(report.missing) == sorted(f"layer{s}.{b}.conv2.conv_offset.{p}" for s in (3, 4) for b in (0, 1)
                                            for p in ("weight", "bias"))


_files = []


def _save(obj, suffix=".pth"):
    import tempfile

    f = tempfile.NamedTemporaryFile(suffix=suffix, delete=False)
    f.close()
    torch.save(obj, f.name)
    _files.append(f.name)
    return f.name


def test_torchvision_state_dict_loads_fully():
    net = torchvision.models.resnet18(weights=None)
    bb = ResNetBackbone(BackboneConfig(depth=18, dcn_stages=(), frozen_bn=True))
    report = load_backbone_weights(bb, _save(net.state_dict()))
    assert report.share == 1.0 and report.unexpected == ["fc.bias", "fc.weight"]
    torch.testing.assert_close(bb.layer3[0].conv1.weight, net.layer3[0].conv1.weight)
    torch.testing.assert_close(bb.bn1.running_var, net.bn1.running_var)


def test_mmdet_checkpoint_with_prefixes_and_dcn_keys_loads():
    src = ResNetBackbone(BackboneConfig(depth=18, dcn_stages=(3, 4)))
    with torch.no_grad():
        src.layer3[0].conv2.conv_offset.weight.normal_()
    ckpt = {"meta": {"epoch": 12, "CLASSES": ("car",)},
            "state_dict": {**{f"img_backbone.{k}": v for k, v in src.state_dict().items()},
                           "img_neck.lateral_convs.0.conv.weight": torch.zeros(1)}}
    dst = ResNetBackbone(BackboneConfig(depth=18, dcn_stages=(3, 4)))
    report = load_backbone_weights(dst, _save(ckpt))
    assert report.share == 1.0 and report.unexpected == ["img_neck.lateral_convs.0.conv.weight"]
    torch.testing.assert_close(dst.layer3[0].conv2.conv_offset.weight, src.layer3[0].conv2.conv_offset.weight)


def test_foreign_or_partial_weights_fail_loudly_with_counts():
    bb = ResNetBackbone(BackboneConfig(depth=18, dcn_stages=()))
    with pytest.raises(WeightsError, match="0 backbone tensors matched"):
        load_backbone_weights(bb, _save({"state_dict": {"encoder.layer.0.weight": torch.zeros(3)}}))
    with pytest.raises(WeightsError, match="with another shape"):  # a ResNet-50 file into a ResNet-18 trunk
        load_backbone_weights(bb, _save(torchvision.models.resnet50(weights=None).state_dict()))
    half = dict(list(torchvision.models.resnet18(weights=None).state_dict().items())[:60])
    with pytest.raises(WeightsError, match=r"matched \(\d+%\), \d+ missing"):
        load_backbone_weights(bb, _save(half), min_match=0.9)
    report = load_backbone_weights(bb, _save(half), min_match=0.3)
    assert 0.3 < report.share < 0.9 and report.missing


def test_unreadable_weights_file(tmp_path):
    bad = tmp_path / "w.pth"
    bad.write_bytes(b"not a checkpoint")
    bb = ResNetBackbone(BackboneConfig(depth=18, dcn_stages=()))
    with pytest.raises(WeightsError, match="cannot read weights"):
        load_backbone_weights(bb, bad)
    with pytest.raises(WeightsError, match="not found"):
        load_backbone_weights(bb, tmp_path / "none.pth")
