"""Tests of the procedural scene generator (quadtk.data.scenes)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadtk.core.classes import EMPTY, NOISE
from quadtk.core.grid import GridSpec
from quadtk.data.scenes import (
    BUS,
    CAR,
    CONSTRUCTION_VEHICLE,
    DRIVEABLE,
    GROUND_CLASSES,
    MANMADE,
    OTHER_FLAT,
    PEDESTRIAN,
    SIDEWALK,
    VEGETATION,
    VEHICLE_CLASSES,
    SceneConfig,
    build_scene,
    default_scene,
    generate_scene,
    resolve_ground,
)

SEEDS = (0, 1, 2, 7, 11)


@pytest.fixture(scope="module")
def scenes():
    return {seed: build_scene(seed) for seed in SEEDS}


# -- determinism ------------------------------------------------------------------------------
def test_same_seed_gives_identical_volume(scenes):
    again = generate_scene(7)
    assert again.dtype == np.uint8 and again.shape == (200, 200, 16)
    assert np.array_equal(again, scenes[7].labels)


def test_different_seeds_differ(scenes):
    a, b = scenes[0].labels, scenes[1].labels
    assert (a != b).mean() > 0.01


def test_default_scene_is_seed_zero_on_surroundocc(scenes):
    labels, grid = default_scene()
    assert grid == GridSpec.surroundocc()
    assert np.array_equal(labels, scenes[0].labels)


# -- content ----------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
def test_every_class_is_present(scenes, seed):
    present = set(np.unique(scenes[seed].labels).tolist())
    missing = set(range(18)) - present
    assert not missing, f"seed {seed} lacks classes {sorted(missing)}"


def test_ground_height_and_layer():
    assert resolve_ground(GridSpec.surroundocc()) == (-1.84, 6)
    assert resolve_ground(GridSpec.occ3d()) == (0.0, 2)
    assert resolve_ground(GridSpec.surroundocc(), -1.0)[1] == 8
    with pytest.raises(ValueError, match="ground_z"):
        resolve_ground(GridSpec((-5, -5, 2.0), 0.5, (20, 20, 4)))


@pytest.mark.parametrize("seed", SEEDS)
def test_ground_layer_is_flat_and_covered(scenes, seed):
    sc = scenes[seed]
    L, kg = sc.labels, sc.ground_layer
    assert kg == 6
    assert np.all(L[:, :, :kg] == EMPTY), "nothing below a one-voxel ground slab"
    # the road is flat: every driveable voxel is in the ground layer
    assert np.unique(np.nonzero(L == DRIVEABLE)[2]).tolist() == [kg]
    # sidewalks are the ground layer plus one kerb layer
    assert np.unique(np.nonzero(L == SIDEWALK)[2]).tolist() == [kg, kg + 1]
    ground_layer = L[:, :, kg]
    assert np.isin(ground_layer, GROUND_CLASSES).mean() > 0.6
    # the ground layer is only missing inside buildings (hollow buildings are unobserved inside)
    hole = ground_layer == EMPTY
    assert 0 < hole.mean() < 0.35
    g = sc.grid
    xc = g.origin[0] + (np.arange(g.shape[0]) + 0.5) * g.voxel_size[0]
    yc = g.origin[1] + (np.arange(g.shape[1]) + 0.5) * g.voxel_size[1]
    in_building = np.zeros_like(hole)
    for ob in sc.objects:
        if ob.label == MANMADE and ob.size[1] > 2.0:
            dx, dy = xc[:, None] - ob.center[0], yc[None, :] - ob.center[1]
            u = np.cos(ob.yaw) * dx + np.sin(ob.yaw) * dy
            v = np.cos(ob.yaw) * dy - np.sin(ob.yaw) * dx
            in_building |= (np.abs(u) <= ob.size[0] / 2) & (np.abs(v) <= ob.size[1] / 2)
    assert np.all(in_building[hole]), f"{int((hole & ~in_building).sum())} ground holes outside buildings"


def test_two_voxel_ground_slab():
    sc = build_scene(2, config=SceneConfig(ground_layers=2))
    assert np.unique(np.nonzero(sc.labels == DRIVEABLE)[2]).tolist() == [5, 6]
    assert np.all(sc.labels[:, :, :5] == EMPTY)


@pytest.mark.parametrize("seed", SEEDS)
def test_nothing_floats_except_crowns_and_signs(scenes, seed):
    sc = scenes[seed]
    L, kg = sc.labels, sc.ground_layer
    occupied = L != EMPTY
    below = np.zeros_like(occupied)
    below[:, :, 1:] = occupied[:, :, :-1]
    floating = occupied & ~below & ~np.isin(L, (NOISE, MANMADE, VEGETATION))
    floating[:, :, : kg + 1] = False
    assert not floating.any(), f"{int(floating.sum())} unsupported voxels, e.g. {np.argwhere(floating)[:3]}"


def _bottom_support(L, cls):
    """Labels of the voxels right under the lowest voxel of each column of class ``cls``."""
    m = L == cls
    cols = m.any(2)
    kmin = np.argmax(m, axis=2)
    xs, ys = np.nonzero(cols)
    assert np.all(kmin[xs, ys] > 0)
    return L[xs, ys, kmin[xs, ys] - 1]


@pytest.mark.parametrize("seed", SEEDS)
def test_vehicles_stand_on_roads_and_pedestrians_on_sidewalks(scenes, seed):
    L = scenes[seed].labels
    on_road = 0
    total = 0
    for cls in VEHICLE_CLASSES:
        under = _bottom_support(L, cls)
        under = under[under != NOISE]
        assert np.isin(under, (DRIVEABLE, OTHER_FLAT)).all(), f"class {cls} not on a road or lot"
        on_road += int((under == DRIVEABLE).sum())
        total += under.size
    assert on_road / total > 0.5  # parking lots (other_flat) hold the rest
    under = _bottom_support(L, PEDESTRIAN)
    assert np.isin(under[under != NOISE], (SIDEWALK,)).all()


@pytest.mark.parametrize("seed", SEEDS)
def test_vehicle_headings_follow_the_lanes(scenes, seed):
    sc = scenes[seed]
    g = sc.grid
    thetas = [r.theta for r in sc.roads]
    checked = 0
    for ob in sc.objects:
        if ob.label not in VEHICLE_CLASSES or ob.label == CONSTRUCTION_VEHICLE:
            continue
        i = int((ob.center[0] - g.origin[0]) // g.voxel_size[0])
        j = int((ob.center[1] - g.origin[1]) // g.voxel_size[1])
        if sc.labels[i, j, sc.ground_layer] != DRIVEABLE:
            continue  # parked in a lot, perpendicular bays
        dev = min(abs(math.remainder(ob.yaw - t, math.pi)) for t in thetas)
        assert dev < 0.1, f"vehicle {ob} is {dev:.2f} rad off every road"
        checked += 1
    assert checked >= 10


def test_object_sizes_in_voxels(scenes):
    L = scenes[0].labels
    car_height = (L == CAR).sum(2)
    assert 3 <= car_height.max() <= 4  # 1.45-1.9 m at 0.5 m voxels
    assert (L == BUS).sum(2).max() in (6, 7)  # 3.0-3.4 m
    for ob in scenes[0].objects:
        if ob.label == CAR:
            assert 4.0 <= ob.size[0] <= 5.0 and 1.7 <= ob.size[1] <= 2.0
        if ob.label == PEDESTRIAN:
            assert (L[..., ob.base_layer:] == PEDESTRIAN).any()


@pytest.mark.parametrize("seed", SEEDS)
def test_occupancy_statistics_are_plausible(scenes, seed):
    L = scenes[seed].labels
    kg = scenes[seed].ground_layer
    occupied = L != EMPTY
    frac = occupied.mean()
    assert 0.05 < frac < 0.25, frac
    assert (L[:, :, kg + 2 :] == EMPTY).mean() > 0.85  # most of the air is empty
    counts = np.bincount(L[occupied], minlength=17)
    big = counts[list(GROUND_CLASSES) + [MANMADE, VEGETATION]].sum()
    assert big / occupied.sum() > 0.8  # background classes dominate
    assert counts[DRIVEABLE] > counts[CAR] > counts[PEDESTRIAN]
    noise = counts[NOISE] / occupied.sum()
    assert 0.0005 <= noise <= 0.002


def test_another_seed_generates():  # its time is measured by benchmarks/bench_synth.py
    L = generate_scene(123)
    assert L.dtype == np.uint8 and L.shape == (200, 200, 16) and (L != EMPTY).any()


# -- config and other grids -------------------------------------------------------------------
def test_config_counts_take_effect():
    cfg = SceneConfig(cars=0, parked_cars=0, parking_lots=0, noise_fraction=0.0)
    L = generate_scene(4, config=cfg)
    assert not (L == CAR).any()
    assert not (L == NOISE).any()
    solid = generate_scene(4, config=SceneConfig(hollow_buildings=False))
    hollow = generate_scene(4)
    assert (solid == MANMADE).sum() > 1.5 * (hollow == MANMADE).sum()


def test_config_validation():
    with pytest.raises(ValueError, match="cars"):
        SceneConfig(cars=-1)
    with pytest.raises(ValueError, match="lanes_per_direction"):
        SceneConfig(lanes_per_direction=(2, 1))
    with pytest.raises(ValueError, match="noise_fraction"):
        SceneConfig(noise_fraction=0.9)
    with pytest.raises(ValueError, match="seed"):
        generate_scene(-1)


def test_occ3d_and_cropped_grids():
    sc = build_scene(3, GridSpec.occ3d())
    assert sc.labels.shape == (200, 200, 16) and sc.ground_layer == 2
    assert np.unique(np.nonzero(sc.labels == DRIVEABLE)[2]).tolist() == [2]
    car_height = (sc.labels == CAR).sum(2).max()
    assert 4 <= car_height <= 5  # 1.45-1.9 m at 0.4 m voxels
    crop = GridSpec.surroundocc().crop((60, 60, 0), (64, 48, 16))
    small = generate_scene(1, crop)
    assert small.shape == (64, 48, 16)
    assert np.isin(small[:, :, 6], GROUND_CLASSES).mean() > 0.5


def test_the_boulevard_layout_is_outside_the_default_ranges():
    from quadtk.data.scenes import LAYOUTS, layout

    assert layout("default") == SceneConfig() and set(LAYOUTS) >= {"default", "boulevard"}
    for seed in range(3):
        default, wide = build_scene(seed), build_scene(seed, config=layout("boulevard"))
        assert default.roads[0].lanes_per_direction <= 2 and default.roads[0].sidewalk_width <= 4.5
        main = wide.roads[0]
        assert main.lanes_per_direction in (3, 4) and main.median_half_width > 0 and main.sidewalk_width >= 5.0
        assert len(wide.roads) == 2  # a crossing road every time
    with pytest.raises(ValueError, match="unknown scene layout 'ring'; known: default, boulevard"):
        layout("ring")
