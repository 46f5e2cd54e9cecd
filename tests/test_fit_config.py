"""The fitter's settings (quadtk.fit.config): files and checks."""

import pytest

from quadtk.fit import FitConfig


def test_config_files(tmp_path):
    p = tmp_path / "fit.toml"
    p.write_text("[fit]\nprimitives = 64\nshape = 'gaussian'\n[fit.lr]\nmeans = 0.02\n")
    cfg = FitConfig.from_file(p)
    assert cfg.primitives == 64 and cfg.shape == "gaussian" and cfg.lr.means == 0.02
    (tmp_path / "bad.json").write_text('{"primitive": 3}')
    with pytest.raises(ValueError, match="unknown fit setting"):
        FitConfig.from_file(tmp_path / "bad.json")
