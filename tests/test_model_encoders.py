"""2D encoders: shapes, strides, normalisation, alignment, state round trip, DINOv2 offline."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from gsffs.errors import InputError
from gsffs.model.encoders import (
    ConvNeXtBlock,
    FeatureEncoders,
    SegmentationHead,
    count_parameters,
    sample_features,
    upsample_features,
)


@pytest.fixture
def transformers_available() -> None:
    """Skip (never fail) where the optional dependency is absent, as in a plain install."""
    pytest.importorskip(
        "transformers", reason="transformers is not installed (optional: gsffs[dinov2])"
    )


def _image(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(seed))


def _check_outputs(out: dict, b: int, h: int, w: int, stride: int, dim: int, k: int) -> None:
    hc, wc = -(-h // stride), -(-w // stride)
    assert out["coarse"].shape == (b, dim, hc, wc)
    assert out["fine"].shape == (b, dim, h, w)
    assert out["coarse_logits"].shape == (b, k, hc, wc)
    assert out["fine_logits"].shape == (b, k, h, w)
    for key in ("coarse", "fine"):
        norms = out[key].norm(dim=1)
        assert torch.allclose(norms, torch.ones_like(norms), atol=1e-5), key


def test_conv_encoders_shapes_strides_and_unit_norm():
    torch.manual_seed(0)
    model = FeatureEncoders()
    assert model.coarse_stride == 8 and model.config["backbone"] == "conv"
    with torch.no_grad():
        _check_outputs(model(_image(2, 135, 240)), 2, 135, 240, 8, 16, 34)
        _check_outputs(model(_image(1, 37, 50)), 1, 37, 50, 8, 16, 34)
    small = FeatureEncoders(dim=8, num_classes=5)
    with torch.no_grad():
        _check_outputs(small(_image(1, 16, 24)), 1, 16, 24, 8, 8, 5)
    with pytest.raises(InputError):
        model(torch.rand(3, 16, 16))


def test_parameter_counts_are_reasonable():
    model = FeatureEncoders()
    counts = {name: count_parameters(child) for name, child in model.named_children()}
    total = count_parameters(model)
    print(f"\nencoder parameters: total {total}, {counts}")
    assert 50_000 < total < 1_000_000  # small enough to train from scratch on a CPU
    assert counts["fine"] < 50_000  # "shallow"
    assert count_parameters(model, trainable_only=True) == total


def test_convnext_block_is_residual_and_keeps_shape():
    block = ConvNeXtBlock(12)
    x = torch.randn(2, 12, 9, 11)
    y = block(x)
    assert y.shape == x.shape
    # Layer scale starts at 1e-6: the block starts as (almost) the identity.
    assert torch.allclose(y, x, atol=1e-4)
    # Chunked MLP rows (the full-resolution path) give the same result as one pass.
    with torch.no_grad():
        block.gamma.fill_(0.5)
        whole = block(x)
        block.chunk_rows = 16  # 198 rows -> 13 chunks
        assert torch.allclose(block(x), whole, atol=1e-6)
    head = SegmentationHead(12, 7)
    assert head(x).shape == (2, 7, 9, 11)


def test_state_round_trip_through_safetensors(tmp_path):
    torch.manual_seed(1)
    model = FeatureEncoders(num_classes=9)
    # Perturb the layer scales so the ConvNeXt blocks matter in the comparison.
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    save_file(model.tensors(), str(tmp_path / "enc.safetensors"))
    (tmp_path / "enc.json").write_text(json.dumps(model.config))
    loaded = FeatureEncoders.from_tensors(
        json.loads((tmp_path / "enc.json").read_text()),
        load_file(str(tmp_path / "enc.safetensors")),
    )
    image = _image(1, 40, 56)
    with torch.no_grad():
        a, b = model(image), loaded(image)
    for key in a:
        assert torch.equal(a[key], b[key]), key
    bad = model.tensors()
    bad.pop(next(iter(bad)))
    with pytest.raises(InputError, match="missing"):
        FeatureEncoders.from_tensors(model.config, bad)
    with pytest.raises(InputError, match="unknown encoder config"):
        FeatureEncoders({"backbone": "conv", "colour": 3})
    with pytest.raises(InputError, match="backbone must be"):
        FeatureEncoders(backbone="resnet")


def test_upsample_and_sample_features_are_pixel_aligned():
    stride, h, w = 8, 3, 4
    # Channel 0 holds the cell's column index, channel 1 its row index.
    cols = torch.arange(w, dtype=torch.float64).expand(h, w)
    rows = torch.arange(h, dtype=torch.float64)[:, None].expand(h, w)
    feats = torch.stack([cols, rows])[None]
    height, width = 20, 30  # padded to 24 x 32 by the encoders, then cropped back
    up = upsample_features(feats, stride, (height, width), normalize=False)
    assert up.shape == (1, 2, height, width)
    # Pixel column j has center j + 0.5, i.e. cell coordinate (j + 0.5) / s - 0.5 (clamped).
    j = torch.arange(width, dtype=torch.float64)
    expected = ((j + 0.5) / stride - 0.5).clamp(0, w - 1)
    assert torch.allclose(up[0, 0, 5], expected)
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).double() + 0.5
    sampled = sample_features(feats, stride, pix, normalize=False)
    assert torch.allclose(sampled, up[0].reshape(2, -1).T, atol=1e-6)
    unit = sample_features(feats + 1, stride, pix)
    assert torch.allclose(unit.norm(dim=1), torch.ones(len(pix), dtype=unit.dtype))
    with pytest.raises(InputError):
        upsample_features(feats, stride, (100, 100))


def test_encoders_can_learn():
    """A few Adam steps on a toy task (left/right half labels + a target feature) lower it."""
    torch.manual_seed(2)
    model = FeatureEncoders(num_classes=2)
    opt = torch.optim.Adam(model.trainable_parameters(), lr=3e-3)
    image = _image(1, 24, 32, seed=3)
    labels = torch.zeros(1, 24, 32, dtype=torch.long)
    labels[..., 16:] = 1
    image[:, :, :, 16:] *= 0.5  # something in the image to tell the halves apart
    target = torch.nn.functional.normalize(torch.arange(16.0), dim=0)[None, :, None, None]

    def loss_fn() -> torch.Tensor:
        out = model(image)
        ce = torch.nn.functional.cross_entropy(out["fine_logits"], labels)
        align = (1 - (out["coarse"] * target).sum(1)).mean() + (
            1 - (out["fine"] * target).sum(1)
        ).mean()
        return ce + align

    first = float(loss_fn().detach())
    for _ in range(10):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    last = float(loss_fn().detach())
    assert last < 0.7 * first, (first, last)


# --- DINOv2 backbone (optional dependency), offline with a tiny random model ----------------


def _tiny_dinov2(path) -> None:
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(3)
    config = Dinov2Config(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, image_size=56, patch_size=14
    )
    Dinov2Model(config).save_pretrained(str(path), safe_serialization=True)


def test_dinov2_backbone_loads_offline_from_a_local_directory(tmp_path, transformers_available):
    src = tmp_path / "dinov2-tiny"
    _tiny_dinov2(src)
    assert (src / "config.json").is_file() and (src / "model.safetensors").is_file()
    model = FeatureEncoders(backbone="dinov2", dinov2_source=str(src))
    assert model.coarse_stride == 14
    backbone = model.coarse.backbone
    assert backbone.out_dim == 32
    # Frozen by default: no gradients, not among the trainable parameters, stays in eval.
    assert not any(p.requires_grad for p in backbone.parameters())
    n_trainable = count_parameters(model, trainable_only=True)
    assert n_trainable == count_parameters(model) - count_parameters(backbone)
    model.train()
    assert not backbone.model.training

    image = _image(1, 135, 240)
    with torch.no_grad():
        out = model(image)
    _check_outputs(out, 1, 135, 240, 14, 16, 34)  # 135x240 -> padded 140x252 -> 10x18

    # Patch tokens reshape row-major: compare with the HF model's own tokens.
    x = (image - model.mean) / model.std
    padded = torch.nn.functional.pad(x, (0, 12, 0, 5), mode="replicate")
    with torch.no_grad():
        tokens = backbone.model(pixel_values=padded).last_hidden_state[:, 1:]
        grid = backbone(x)
    assert grid.shape == (1, 32, 10, 18)
    assert torch.allclose(grid[0, :, 3, 7], tokens[0, 3 * 18 + 7], atol=1e-6)

    # Gradients reach the projection but not the frozen backbone.
    out = model(image)
    out["coarse"].sum().backward()
    assert model.coarse.proj[0].weight.grad is not None
    assert all(p.grad is None for p in backbone.parameters())

    # The saved model rebuilds without the source directory (config carries the HF config).
    config = json.loads(json.dumps(model.config))
    tensors = model.tensors()
    for f in src.iterdir():
        f.unlink()
    src.rmdir()
    loaded = FeatureEncoders.from_tensors(config, tensors)
    with torch.no_grad():
        again = loaded(image)
    for key in out:
        assert torch.allclose(out[key], again[key], atol=1e-6), key

    tuned = FeatureEncoders.from_tensors({**config, "finetune_backbone": True}, tensors)
    assert all(p.requires_grad for p in tuned.coarse.backbone.parameters())


def test_dinov2_without_weights_is_a_clear_input_error(tmp_path, transformers_available):
    with pytest.raises(InputError, match="no DINOv2 weights"):
        FeatureEncoders(backbone="dinov2", dinov2_source=str(tmp_path))  # empty directory
    with pytest.raises(InputError, match="backbone='conv'"):
        FeatureEncoders(backbone="dinov2", dinov2_source=None)
