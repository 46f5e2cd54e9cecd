"""Info pickles (quadtk.io.infos): frames in file order, path resolution, one-line errors."""

from __future__ import annotations

import json
import pickle

import pytest

from quadtk.data.datasets import OccupancyDataset
from quadtk.io.infos import DatasetError, load_infos, resolve_path


def _write(path, data):
    path.write_bytes(pickle.dumps(data))
    return path


def test_flat_list_and_scene_dict_layouts(tmp_path):
    frames = [{"token": "a", "scene_name": "scene-1"}, {"token": "b", "scene_token": "t2"}, {"token": "c"}]
    flat = _write(tmp_path / "flat.pkl", {"infos": frames, "metadata": {"version": "v1.0-mini"}})
    got, meta = load_infos(flat)
    assert [(s, f["token"]) for s, f in got] == [("scene-1", "a"), ("t2", "b"), ("", "c")]
    assert meta == {"version": "v1.0-mini"}
    scenes = _write(tmp_path / "scenes.pkl", {"infos": {"scene-2": frames[:2], "scene-1": frames[2:]}})
    got, meta = load_infos(scenes)
    assert [(s, f["token"]) for s, f in got] == [("scene-2", "a"), ("scene-2", "b"), ("scene-1", "c")]
    assert meta == {}
    bare = _write(tmp_path / "bare.pkl", frames)  # a list without the 'infos' dict
    assert [f["token"] for _, f in load_infos(bare)[0]] == ["a", "b", "c"]


def test_bad_infos_raise_dataset_error_naming_file_and_key(tmp_path):
    with pytest.raises(DatasetError, match="nope.pkl: info file not found"):
        load_infos(tmp_path / "nope.pkl")
    junk = tmp_path / "junk.pkl"
    junk.write_bytes(b"\x00not a pickle")
    with pytest.raises(DatasetError, match="junk.pkl: cannot read the info pickle") as err:
        load_infos(junk)
    assert len(str(err.value).splitlines()) == 1
    nokey = tmp_path / "nokey.pkl"
    nokey.write_bytes(pickle.dumps({"data_list": []}))
    with pytest.raises(DatasetError, match="nokey.pkl: key 'infos' missing"):
        load_infos(nokey)
    with pytest.raises(DatasetError, match=r"odd.pkl: frame 1 must be a dict"):
        load_infos(_write(tmp_path / "odd.pkl", {"infos": [{"token": "a"}, "b"]}))
    with pytest.raises(DatasetError, match=r"seq.pkl: infos\['s'\] must be a list"):
        load_infos(_write(tmp_path / "seq.pkl", {"infos": {"s": 3}}))


def test_incomplete_synthetic_dataset_is_refused(synth_root, tmp_path):
    for f in synth_root.iterdir():
        if f.is_file():
            (tmp_path / f.name).write_bytes(f.read_bytes())
    assert load_infos(tmp_path / "synth_infos_train.pkl")[0]  # complete: readable
    m = json.loads((tmp_path / "synth_train.manifest.json").read_text())
    m["status"] = "in_progress"
    (tmp_path / "synth_train.manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="not complete"):
        load_infos(tmp_path / "synth_infos_train.pkl")
    with pytest.raises(DatasetError, match="not complete"):
        OccupancyDataset(tmp_path / "synth_infos_train.pkl")


def test_resolve_path(tmp_path):
    img = tmp_path / "samples" / "CAM_FRONT" / "x.jpg"
    img.parent.mkdir(parents=True)
    img.write_bytes(b"")
    assert resolve_path(tmp_path, "samples/CAM_FRONT/x.jpg") == img
    assert resolve_path(str(tmp_path), "./data/nuscenes/samples/CAM_FRONT/x.jpg") == img  # real infos' prefix
    assert resolve_path(tmp_path / "elsewhere", str(img)) == img  # absolute and present
    assert resolve_path(tmp_path, "gts/missing.npy") == tmp_path / "gts" / "missing.npy"  # nothing exists
