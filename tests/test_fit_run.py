"""Fitting files and datasets (quadtk/fit/run.py): the frames of a dataset."""

import pytest


def test_dataset_frames_of_an_infos_pickle(tmp_path):
    """Frames of an infos pickle: each one's occ_path, found from the pickle's folder, named by token."""
    import pickle

    from quadtk.fit.run import dataset_frames

    (tmp_path / "gts" / "s1").mkdir(parents=True)
    for name in ("t0", "t1"):
        (tmp_path / "gts" / "s1" / f"{name}.npy").write_bytes(b"")
    frames = [{"token": "t1", "occ_path": "./data/nuscenes/gts/s1/t1.npy"}, {"token": "t0", "occ_path": "gts/s1/t0.npy"}]
    infos = tmp_path / "infos.pkl"
    infos.write_bytes(pickle.dumps({"infos": {"s1": frames}}))
    assert dataset_frames(infos) == [(t, (tmp_path / "gts" / "s1" / f"{t}.npy").resolve()) for t in ("t0", "t1")]
    infos.write_bytes(pickle.dumps({"infos": [{"token": "t2"}]}))
    with pytest.raises(ValueError, match="infos.pkl: frame 0 has no 'occ_path' key"):
        dataset_frames(infos)
    infos.write_bytes(b"\x00junk")
    with pytest.raises(ValueError, match="infos.pkl: cannot read the info pickle") as err:
        dataset_frames(infos)
    assert len(str(err.value).splitlines()) == 1

