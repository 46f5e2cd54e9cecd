"""Grid spec, class table and superquadric container, its volume and its split along the longest axis."""

import math

import numpy as np
import pytest
import torch

from quadtk import CLASS_NAMES, PALETTE, GridSpec, ParamRanges, Superquadrics, activate, deactivate
from quadtk.core import grid_bounds, split_longest_axis, superquadric_volume
from quadtk.core.classes import class_index
from quadtk.core.random import random_superquadrics
from quadtk.core.superquadrics import matrix_to_quat, matrix_to_quat_np, quat_to_matrix, quat_to_matrix_np, world_to_local


def test_grid_presets_and_centres():
    g = GridSpec.surroundocc()
    assert g.shape == (200, 200, 16) and g.num_voxels == 640000
    assert g.upper == (50.0, 50.0, 3.0)
    c = g.centers()
    assert c.shape == (200, 200, 16, 3)
    assert torch.allclose(c[0, 0, 0], torch.tensor([-49.75, -49.75, -4.75]))
    assert GridSpec.occ3d().upper[2] == pytest.approx(5.4)
    assert GridSpec.from_dict(g.to_dict()) == g
    sub = g.crop((10, 20, 0), (64, 64, 16))
    assert sub.origin == (-45.0, -40.0, -5.0) and sub.shape == (64, 64, 16)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(origin=(0, 0, 0), voxel_size=-0.5, shape=(4, 4, 4)), "voxel_size"),
        (dict(origin=(0, 0, float("nan")), voxel_size=0.5, shape=(4, 4, 4)), "origin"),
        (dict(origin=(0, 0, 0), voxel_size=0.5, shape=(4, 0, 4)), "shape"),
        (dict(origin=(0, 0, 0), voxel_size=0.5, shape=(4, 4.5, 4)), "shape"),
        (dict(origin=(0, 0), voxel_size=0.5, shape=(4, 4, 4)), "origin"),
    ],
)
def test_invalid_grid_is_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GridSpec(**kwargs)


def test_class_table():
    assert len(CLASS_NAMES) == len(PALETTE) == 18
    assert class_index("car") == 4 and CLASS_NAMES[17] == "empty"
    assert PALETTE[16] == (0, 175, 0)
    with pytest.raises(ValueError, match="unknown class"):
        class_index("spaceship")


def test_rotations_round_trip():
    q = torch.nn.functional.normalize(torch.randn(100, 4, dtype=torch.float64), dim=-1)
    R = quat_to_matrix(q)
    eye = torch.eye(3, dtype=torch.float64).expand(100, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye)
    assert torch.allclose(torch.det(R), torch.ones(100, dtype=torch.float64))
    q2 = matrix_to_quat(R)
    torch.testing.assert_close(quat_to_matrix(q2), R)
    # a 90 degree turn about z takes the local x axis to world y
    qz = torch.tensor([[2**-0.5, 0, 0, 2**-0.5]], dtype=torch.float64)
    torch.testing.assert_close(quat_to_matrix(qz)[0] @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                               torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(world_to_local(qz)[0] @ torch.tensor([0.0, 1.0, 0], dtype=torch.float64),
                               torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))


def test_numpy_rotations_are_the_torch_ones_in_float64():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        assert np.allclose(matrix_to_quat_np(quat_to_matrix_np(q)), q, atol=1e-9)
    q = rng.normal(size=(7, 4))  # not normalised: normalised first
    R = quat_to_matrix_np(q)
    assert R.dtype == np.float64 and R.shape == (7, 3, 3)
    assert np.array_equal(R, quat_to_matrix(torch.from_numpy(q)).numpy())
    assert np.array_equal(matrix_to_quat_np(R), matrix_to_quat(torch.from_numpy(R)).numpy())
    assert matrix_to_quat_np(np.eye(3).tolist()).tolist() == [1.0, 0.0, 0.0, 0.0]


def test_activation_round_trip():
    g = GridSpec.surroundocc()
    ranges = ParamRanges(scale_max=10.0)
    sq = random_superquadrics(50, g, batch_size=2, dtype=torch.float64, margin=1.0)
    back = activate(deactivate(sq, g, ranges), g, ranges)
    for name, t in sq.tensors().items():
        torch.testing.assert_close(getattr(back, name), t, atol=1e-6, rtol=1e-6, msg=name)


def test_create_broadcasts_and_one_hot():
    sq = Superquadrics.create([[0, 0, 0], [1, 1, 1]], [1.0, 2.0, 3.0], semantics=[4, 11], eps1=0.5)
    assert sq.batch_size == 1 and sq.num_primitives == 2 and sq.num_classes == 17
    assert sq.semantics[0, 1, 11] == 1 and sq.eps1.shape == (1, 2)
    assert torch.equal(sq.quats[0, 0], torch.tensor([1.0, 0, 0, 0]))
    sq.validate()
    both = Superquadrics.cat([sq, sq])
    assert both.num_primitives == 4


def test_param_ranges_validate():
    with pytest.raises(ValueError, match="scale range"):
        ParamRanges(scale_min=1.0, scale_max=0.5)
    with pytest.raises(ValueError, match="eps range"):
        ParamRanges(eps_min=0.0)


def test_grid_bounds_follow_the_tensor():
    g = GridSpec((-2.0, 0.0, 1.0), 0.5, (4, 6, 2))
    lo, hi = grid_bounds(g, torch.zeros(1, dtype=torch.float64))
    assert lo.dtype == hi.dtype == torch.float64
    assert lo.tolist() == [-2.0, 0.0, 1.0] and hi.tolist() == [0.0, 3.0, 2.0]


def test_volume_special_cases_for_tensors_and_numbers():
    # eps = 1: ellipsoid 4/3 pi abc; eps1 = eps2 -> 0: box 8abc; eps = 2: octahedron 4/3 abc
    s = torch.tensor([[1.0, 2.0, 3.0]])
    one, tiny = torch.ones(1), torch.full((1,), 1e-3)
    torch.testing.assert_close(superquadric_volume(s, one, one), torch.tensor([4 / 3 * math.pi * 6]))
    torch.testing.assert_close(superquadric_volume(s, tiny, tiny), torch.tensor([8.0 * 6]), rtol=1e-2, atol=0)
    assert superquadric_volume((1, 2, 3), 1.0, 1.0) == pytest.approx(4 / 3 * math.pi * 6, rel=1e-12)
    assert superquadric_volume((1, 2, 3), 1e-3, 1e-3) == pytest.approx(8 * 6, rel=1e-2)
    assert superquadric_volume((1, 2, 3), 2.0, 2.0) == pytest.approx(4 / 3 * 6, rel=1e-12)
    # numbers are evaluated in float64, like float64 tensors; a tensor with plain exponents takes its dtype
    v = superquadric_volume(np.array([[1.0, 2.0, 3.0], [0.5, 0.5, 4.0]]), np.array([0.3, 1.7]), np.array([1.2, 0.2]))
    t = superquadric_volume(torch.tensor([[1.0, 2.0, 3.0], [0.5, 0.5, 4.0]], dtype=torch.float64),
                            torch.tensor([0.3, 1.7], dtype=torch.float64), torch.tensor([1.2, 0.2], dtype=torch.float64))
    assert isinstance(v, np.ndarray) and np.array_equal(v, t.numpy())
    assert superquadric_volume(s, 1.0, 1.0).dtype == torch.float32


def test_split_longest_axis_halves_cover_the_parent():
    # long along its local y, turned 90 degrees about z: the longest axis is the world x axis
    c = math.cos(math.pi / 4)
    sq = Superquadrics.create([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]], [[1.0, 4.0, 0.5], [2.0, 1.0, 1.0]],
                              quats=[[c, 0, 0, c], [1.0, 0, 0, 0]], dtype=torch.float64)
    scales = sq.scales.clone().requires_grad_(True)
    side = torch.tensor([[1, 0]])
    out = split_longest_axis(sq.replace(scales=scales), side)
    torch.testing.assert_close(out.means[0, 0], torch.tensor([-1.0, 2.0, 3.0], dtype=torch.float64))  # + (s_y / 2) r_y
    assert out.scales[0, 0].tolist() == [1.0, 2.0, 0.5]
    assert torch.equal(out.means[0, 1], sq.means[0, 1]) and torch.equal(out.scales[0, 1], sq.scales[0, 1])
    out.means[0, 0, 0].backward()  # the offset follows the split axis's extent
    torch.testing.assert_close(scales.grad[0, 0], torch.tensor([0.0, -0.5, 0.0], dtype=torch.float64))
    other = split_longest_axis(sq, -side)
    torch.testing.assert_close(other.means[0, 0], torch.tensor([3.0, 2.0, 3.0], dtype=torch.float64))
    # the halved axis is kept at least scale_min; the other axes are left as they are
    small = split_longest_axis(sq, torch.tensor([[0, 1]]), scale_min=1.5)
    assert small.scales[0, 1].tolist() == [1.5, 1.0, 1.0] and small.means[0, 1].tolist() == [1.0, 0.0, 0.0]


def test_resolve_device_is_the_one_check_of_a_device_name(monkeypatch):
    from quadtk.core.device import NO_GPU, resolve_device
    from quadtk.fit import FitConfig, fit
    from quadtk.train import select_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == "cpu" and resolve_device("cpu") == "cpu"
    with pytest.raises(ValueError, match="device must be one of auto, cpu, cuda"):
        resolve_device("gpu")
    labels = torch.full((4, 4, 4), 17, dtype=torch.uint8)
    for call in (lambda: resolve_device("cuda"), lambda: select_device("cuda", env={}),
                 lambda: fit(labels, GridSpec((0.0, 0.0, 0.0), 1.0, (4, 4, 4)), FitConfig(device="cuda"))):
        with pytest.raises(ValueError) as e:
            call()
        assert str(e.value) == NO_GPU
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda" and resolve_device("cuda") == "cuda"
