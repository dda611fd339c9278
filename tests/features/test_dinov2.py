"""The DINOv2 loader on tiny random checkpoints saved in both published layouts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from worker.features import ExtractorError, get_extractor
from worker.features.vit import DinoVisionTransformer, ViTConfig

TINY = ViTConfig(embed_dim=32, depth=2, num_heads=2, num_registers=0, pos_grid=4)


def _random_model(cfg: ViTConfig, seed: int = 0) -> DinoVisionTransformer:
    torch.manual_seed(seed)
    model = DinoVisionTransformer(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.2)
    return model


def _save_hub(model: DinoVisionTransformer, path: Path) -> Path:
    torch.save(model.state_dict(), path)
    return path


def _save_hf(model: DinoVisionTransformer, directory: Path) -> Path:
    """Write the state dict under transformers' Dinov2Model names (spelled out independently)."""
    cfg, sd = model.cfg, model.state_dict()
    hf = {
        "embeddings.cls_token": sd["cls_token"],
        "embeddings.mask_token": sd["mask_token"],
        "embeddings.position_embeddings": sd["pos_embed"],
        "embeddings.patch_embeddings.projection.weight": sd["patch_embed.proj.weight"],
        "embeddings.patch_embeddings.projection.bias": sd["patch_embed.proj.bias"],
        "layernorm.weight": sd["norm.weight"],
        "layernorm.bias": sd["norm.bias"],
    }
    if cfg.num_registers:
        hf["embeddings.register_tokens"] = sd["register_tokens"]
    d = cfg.embed_dim
    for i in range(cfg.depth):
        b, e = f"blocks.{i}.", f"encoder.layer.{i}."
        for kind in ("weight", "bias"):
            qkv = sd[f"{b}attn.qkv.{kind}"]
            for j, name in enumerate(("query", "key", "value")):
                hf[f"{e}attention.attention.{name}.{kind}"] = qkv[j * d : (j + 1) * d].clone()
            hf[f"{e}attention.output.dense.{kind}"] = sd[f"{b}attn.proj.{kind}"]
            hf[f"{e}norm1.{kind}"] = sd[f"{b}norm1.{kind}"]
            hf[f"{e}norm2.{kind}"] = sd[f"{b}norm2.{kind}"]
            hf[f"{e}mlp.fc1.{kind}"] = sd[f"{b}mlp.fc1.{kind}"]
            hf[f"{e}mlp.fc2.{kind}"] = sd[f"{b}mlp.fc2.{kind}"]
        hf[f"{e}layer_scale1.lambda1"] = sd[f"{b}ls1.gamma"]
        hf[f"{e}layer_scale2.lambda1"] = sd[f"{b}ls2.gamma"]
    directory.mkdir()
    config = {
        "model_type": "dinov2",
        "hidden_size": d,
        "num_hidden_layers": cfg.depth,
        "num_attention_heads": cfg.num_heads,
        "patch_size": cfg.patch_size,
        "layer_norm_eps": 1e-6,
        "use_swiglu_ffn": False,
    }
    (directory / "config.json").write_text(json.dumps(config))
    torch.save(hf, directory / "pytorch_model.bin")
    return directory


def _images(n: int, seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (50 + 7 * i, 60, 3), dtype=np.uint8) for i in range(n)]


@pytest.mark.parametrize("registers", [0, 4])
def test_hub_and_hf_layouts_give_the_same_vectors(tmp_path: Path, registers: int) -> None:
    cfg = ViTConfig(embed_dim=32, depth=2, num_heads=2, num_registers=registers, pos_grid=4)
    model = _random_model(cfg)
    hub = _save_hub(model, tmp_path / "tiny.pth")
    hf = _save_hf(model, tmp_path / "hf")
    a = get_extractor("dinov2", weights=hub, num_heads=2, image_size=42)
    b = get_extractor("dinov2", weights=hf, image_size=42)
    ims = _images(3)
    va, vb = a.extract(ims), b.extract(ims)
    assert va.shape == (3, 32) and va.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(va, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(va, vb, atol=1e-5)
    # Different images must give different vectors (the network is really applied).
    assert float(va[0] @ va[1]) < 0.9999
    assert a.id.startswith("dinov2:") and a.id.split(":")[1] != b.id.split(":")[1]


def test_matches_a_direct_forward_pass(tmp_path: Path) -> None:
    """GeM of the last normalised patch tokens, computed here with plain torch ops."""
    model = _random_model(TINY, seed=3)
    ext = get_extractor(
        "dinov2", weights=_save_hub(model, tmp_path / "t.pth"), num_heads=2, image_size=56
    )
    im = _images(1)[0]
    x = ext._preprocess([im])
    with torch.no_grad():
        t = model.patch_embed.proj(x).flatten(2).transpose(1, 2)
        t = torch.cat([model.cls_token, t], 1) + model.interpolate_pos_encoding(4, 4)
        for blk in model.blocks:
            h = blk.norm1(t)
            q, k, v = blk.attn.qkv(h).reshape(1, -1, 3, 2, 16).permute(2, 0, 3, 1, 4)
            att = torch.softmax(q @ k.transpose(-1, -2) / 4.0, -1) @ v
            t = t + blk.ls1(blk.attn.proj(att.transpose(1, 2).reshape(1, -1, 32)))
            t = t + blk.ls2(blk.mlp(blk.norm2(t)))
        p = model.norm(t)[:, 1:].clamp(min=1e-6).pow(3).mean(1).pow(1 / 3)
    ref = (p / p.norm()).numpy()
    np.testing.assert_allclose(ext.extract([im]), ref, atol=1e-5)


def test_layer_and_facet_options_and_determinism(tmp_path: Path) -> None:
    hub = _save_hub(_random_model(TINY), tmp_path / "t.pth")
    ims = _images(4)
    base = get_extractor("dinov2", weights=hub, num_heads=2, image_size=28)
    v1 = base.extract(ims, batch_size=3)
    np.testing.assert_allclose(v1, base.extract(ims, batch_size=1), atol=1e-6)
    ids = {base.id}
    for opts in ({"layer": 0}, {"facet": "value"}, {"facet": "key", "layer": 0}):
        ext = get_extractor("dinov2", weights=hub, num_heads=2, image_size=28, **opts)
        v = ext.extract(ims)
        assert v.shape == (4, 32) and not np.allclose(v, v1)
        ids.add(ext.id)
    assert len(ids) == 4  # options are part of the id


def test_missing_weights_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ExtractorError, match=r"dinov2_vitb14_pretrain\.pth from the DINOv2"):
        get_extractor("dinov2_vitb14")
    with pytest.raises(ExtractorError, match=r"dinov2_vits14_reg4_pretrain\.pth"):
        get_extractor("dinov2_vits14_reg", weights=tmp_path / "nope.pth")
    with pytest.raises(ExtractorError, match=r"dinov2_vitl14_pretrain\.pth"):
        get_extractor("dinov2_vitl14", weights=tmp_path)  # empty directory


def test_wrong_architecture_is_refused(tmp_path: Path) -> None:
    hub = _save_hub(_random_model(TINY), tmp_path / "t.pth")
    with pytest.raises(ExtractorError, match="not dinov2_vitb14"):
        get_extractor("dinov2_vitb14", weights=hub)


def test_bad_input_is_rejected(tmp_path: Path) -> None:
    ext = get_extractor(
        "dinov2",
        weights=_save_hub(_random_model(TINY), tmp_path / "t.pth"),
        num_heads=2,
        image_size=28,
    )
    with pytest.raises(ValueError, match="HxWx3"):
        ext.extract([np.zeros((10, 10), np.uint8)])
    with pytest.raises(ValueError, match="uint8"):
        ext.extract([np.zeros((10, 10, 3), np.float32)])
    with pytest.raises(ExtractorError, match="unknown extractor"):
        get_extractor("resnet50")
