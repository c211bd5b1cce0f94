"""Gaussian model: initialisation, SH colour, PLY (3DGS layout) and safetensors round trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gsffs.checkpoint import load_checkpoint, save_checkpoint
from gsffs.errors import InputError
from gsffs.model.gaussians import GaussianModel
from gsffs.model.sh import SH_C0, eval_sh


def _random_model(n: int = 50, degree: int = 3) -> GaussianModel:
    g = torch.Generator().manual_seed(0)
    bases = (degree + 1) ** 2
    return GaussianModel(
        torch.randn(n, 3, generator=g),
        torch.randn(n, 3, generator=g) - 3,
        torch.randn(n, 4, generator=g),
        torch.randn(n, generator=g),
        torch.randn(n, 3, generator=g),
        torch.randn(n, bases - 1, 3, generator=g) * 0.1,
    )


def test_from_points_scales_from_neighbours_and_colours():
    # A 10x10x10 lattice of spacing 0.5: every point's 3 nearest neighbours are at 0.5.
    axis = np.arange(10) * 0.5
    pts = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    cols = np.tile(np.array([[255, 0, 128]], dtype=np.uint8), (len(pts), 1))
    model = GaussianModel.from_points(pts, cols, sh_degree=2)
    assert len(model) == 1000 and model.sh_degree == 2
    assert torch.allclose(model.scales, torch.full((1000, 3), 0.5), atol=1e-5)
    assert torch.allclose(model.opacities, torch.full((1000,), 0.1), atol=1e-6)
    rgb = model.colors(torch.tensor([20.0, 0.0, 0.0]))
    assert torch.allclose(rgb[0], torch.tensor([1.0, 0.0, 128 / 255]), atol=1e-5)


def test_from_points_rejects_bad_points():
    with pytest.raises(InputError, match="non-empty"):
        GaussianModel.from_points(np.zeros((0, 3)))
    with pytest.raises(InputError, match="NaN"):
        GaussianModel.from_points(np.array([[0.0, np.nan, 0.0], [1.0, 1.0, 1.0]]))


def test_sh_degree_one_matches_formula():
    coeffs = torch.zeros(1, 4, 3)
    coeffs[0, 0] = 1.0
    coeffs[0, 2] = 2.0  # the z basis: + C1 * z
    d = torch.tensor([[0.0, 0.6, 0.8]])
    expected = SH_C0 * 1.0 + 0.4886025119029199 * 0.8 * 2.0 + 0.5
    assert torch.allclose(eval_sh(1, coeffs, d), torch.full((1, 3), expected))


def test_ply_round_trip_is_identical_and_standard(tmp_path):
    from plyfile import PlyData

    model = _random_model()
    path = tmp_path / "scene.ply"
    model.save_ply(path)
    names = PlyData.read(str(path))["vertex"].data.dtype.names
    assert names[:9] == ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2")
    assert names[-8:] == (
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
    )
    assert len([n for n in names if n.startswith("f_rest_")]) == 45
    back = GaussianModel.load_ply(path)
    for (name, a), (_, b) in zip(model.named_parameters(), back.named_parameters(), strict=True):
        assert torch.equal(a, b), name
    # 3DGS layout: f_rest is channel-major (all red bases first).
    red_first = PlyData.read(str(path))["vertex"]["f_rest_1"][0]
    assert red_first == pytest.approx(float(model.sh_rest[0, 1, 0].detach()))


def test_ply_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        GaussianModel.load_ply(tmp_path / "none.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply at all")
    with pytest.raises(InputError, match="bad.ply"):
        GaussianModel.load_ply(bad)


def test_checkpoint_round_trip_and_no_pickle(tmp_path):
    model = _random_model(degree=1)
    path = tmp_path / "ckpt.safetensors"
    save_checkpoint(path, model.tensors(), {"iteration": 7})
    tensors, meta = load_checkpoint(path)
    assert meta == {"iteration": 7}
    back = GaussianModel.from_tensors(tensors)
    assert torch.equal(back.sh_rest, model.sh_rest)
    assert not list(tmp_path.glob("*.tmp"))  # the temp file was renamed away
    (tmp_path / "evil.safetensors").write_bytes(b"\x80\x04K\x01.")  # a pickle, not safetensors
    with pytest.raises(InputError, match="not a valid safetensors"):
        load_checkpoint(tmp_path / "evil.safetensors")
