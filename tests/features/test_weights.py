"""``geoloc weights fetch/list`` against a real HTTP server on 127.0.0.1, and weight discovery.

Checkpoints are made here: a tiny ViT for the download mechanics, and the real dinov2_vits14
layout (384 wide, 12 blocks, float16 to halve the bytes, small position grid) where the loader
checks the architecture.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from service.cli import cli
from service.config import get_settings
from tests.features.http_server import serve
from tests.features.test_dinov2 import _images, _random_model, _save_hf
from worker.features import ExtractorError, get_extractor
from worker.features.vit import VARIANTS, DinoVisionTransformer, ViTConfig
from worker.features.weights_store import fetch, release_url, verify

TINY = ViTConfig(embed_dim=32, depth=2, num_heads=2, pos_grid=4)
FN = "dinov2_vits14_pretrain.pth"


def _bytes(sd: dict[str, torch.Tensor]) -> bytes:
    buf = io.BytesIO()
    torch.save(sd, buf)
    return buf.getvalue()


@pytest.fixture(scope="module")
def tiny_ckpt() -> bytes:
    return _bytes(_random_model(TINY).state_dict())


@pytest.fixture(scope="module")
def vits14_model() -> DinoVisionTransformer:
    """dinov2_vits14's key layout and widths (what the loader checks), random weights."""
    from dataclasses import replace

    cfg = replace(VARIANTS["vits14"], pos_grid=4)
    return _random_model(cfg, seed=5).half().float()


@pytest.fixture(scope="module")
def vits14_ckpt(vits14_model: DinoVisionTransformer) -> bytes:
    return _bytes({k: v.half() for k, v in vits14_model.state_dict().items()})


def _cli(*args: str) -> tuple[int, str]:
    get_settings.cache_clear()
    r = CliRunner().invoke(cli, list(args))
    return r.exit_code, r.output + (str(r.exception) if r.exit_code and r.exception else "")


def _wdir() -> Path:
    get_settings.cache_clear()
    return get_settings().weights_dir


def test_fetch_records_size_and_sha256_and_list_verifies(tiny_ckpt: bytes) -> None:
    with serve(files={FN: tiny_ckpt}) as srv:
        code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN))
        assert code == 0, out
        digest = hashlib.sha256(tiny_ckpt).hexdigest()
        path = _wdir() / FN
        assert path.read_bytes() == tiny_ckpt and not (_wdir() / (FN + ".part")).exists()
        rec = json.loads((_wdir() / (FN + ".json")).read_text())
        assert rec["size"] == len(tiny_ckpt) and rec["sha256"] == digest
        assert rec["url"] == srv.url(FN) and rec["pinned"] is False
        assert rec["sha256_source"] == "computed at download"
        assert digest in out and "fetched" in out

        # Present and verified: no second download.
        code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN))
        assert code == 0 and "already present, verified" in out
        assert len(srv.requests) == 1

    code, out = _cli("weights", "list")
    assert code == 0, out
    line = next(ln for ln in out.splitlines() if ln.startswith("dinov2_vits14 "))
    assert "verified" in line and digest in line
    assert "absent" in next(ln for ln in out.splitlines() if ln.startswith("dinov2_vitb14 "))
    # The fetched file is the one a generic extractor loads, and its id carries the hash.
    ext = get_extractor("dinov2", weights=path, num_heads=2, image_size=28)
    assert ext.id.split(":")[1] == digest[:16]


def test_release_urls_are_torch_hubs() -> None:
    base = "https://dl.fbaipublicfiles.com/dinov2"
    assert release_url("dinov2_vitb14") == f"{base}/dinov2_vitb14/dinov2_vitb14_pretrain.pth"
    assert (
        release_url("dinov2_vitg14_reg")
        == f"{base}/dinov2_vitg14/dinov2_vitg14_reg4_pretrain.pth"
    )
    code, out = _cli("weights", "fetch", "dinov2_vitx14")
    assert code == 1 and "unknown DINOv2 checkpoint" in out


def test_pinned_sha256_mismatch_is_refused_and_removed(tiny_ckpt: bytes) -> None:
    wrong = "0" * 64
    with serve(files={FN: tiny_ckpt}) as srv:
        code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN),
                         "--sha256", wrong)  # fmt: skip
        assert code == 1 and "not the pinned" in out and "refused and removed" in out
        assert not _wdir().exists() or not any(_wdir().iterdir())

        code, out = _cli("weights", "fetch", "dinov2_vits14", "--sha256", "abc")
        assert code == 1 and "64 hex digits" in out

        good = hashlib.sha256(tiny_ckpt).hexdigest().upper()  # case does not matter
        code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN),
                         "--sha256", good)  # fmt: skip
        assert code == 0 and "pinned with --sha256" in out
        assert json.loads((_wdir() / (FN + ".json")).read_text())["pinned"] is True
        # A pin that the stored file does not match: refused and removed as well.
        code, out = _cli("weights", "fetch", "dinov2_vits14", "--sha256", wrong)
        assert code == 1 and "refused and removed" in out and not (_wdir() / FN).exists()


def test_a_file_changed_after_download_is_refused_at_load(tiny_ckpt: bytes) -> None:
    with serve(files={FN: tiny_ckpt}) as srv:
        assert _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN))[0] == 0
        path = _wdir() / FN
        get_extractor("dinov2", weights=path, num_heads=2, image_size=28)  # fine as fetched

        data = bytearray(tiny_ckpt)
        data[-100] ^= 0xFF  # same size, one byte flipped, right away (same mtime tick possible)
        path.write_bytes(bytes(data))
        with pytest.raises(ExtractorError, match="changed since it was fetched: SHA-256"):
            get_extractor("dinov2", weights=path, num_heads=2, image_size=28)
        with pytest.raises(ExtractorError, match="changed since it was fetched: SHA-256"):
            get_extractor("dinov2", weights=_wdir(), num_heads=2, image_size=28)  # the folder
        path.write_bytes(tiny_ckpt + b"x")
        with pytest.raises(ExtractorError, match=r"bytes, recorded \d+"):
            verify(path)

        code, out = _cli("weights", "list")
        assert code == 1 and "changed" in out
        code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN))
        assert code == 1 and "changed since it was fetched" in out and "--force" in out
        code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN), "--force")
        assert code == 0, out
        assert path.read_bytes() == tiny_ckpt


def test_interrupted_download_resumes_with_a_range_request(tiny_ckpt: bytes) -> None:
    wdir = _wdir()
    with serve(files={FN: tiny_ckpt}, cut={FN: 1000}) as srv:
        code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN))
        assert code == 1 and f"interrupted after 1000 of {len(tiny_ckpt)} bytes" in out
        part = wdir / (FN + ".part")
        assert part.read_bytes() == tiny_ckpt[:1000] and not (wdir / FN).exists()
        code, out = _cli("weights", "list")
        assert "partial" in out and "1000 bytes downloaded" in out

        code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN))
        assert code == 0, out
        assert srv.requests == [(FN, None), (FN, "bytes=1000-")]
        assert (wdir / FN).read_bytes() == tiny_ckpt and not part.exists()
        assert verify(wdir / FN).sha256 == hashlib.sha256(tiny_ckpt).hexdigest()


def test_resume_restarts_when_the_server_ignores_ranges(tmp_path: Path, tiny_ckpt: bytes) -> None:
    with serve(files={FN: tiny_ckpt}, cut={FN: 700}, ranges=False) as srv:
        with pytest.raises(ExtractorError, match="interrupted after 700"):
            fetch("dinov2_vits14", tmp_path, url=srv.url(FN))
        seen: list[tuple[int, int | None]] = []
        rec, fetched = fetch("dinov2_vits14", tmp_path, url=srv.url(FN),
                             progress=lambda d, t: seen.append((d, t)))  # fmt: skip
        assert fetched and (tmp_path / FN).read_bytes() == tiny_ckpt
        assert rec.sha256 == hashlib.sha256(tiny_ckpt).hexdigest()
        assert seen[0] == (0, len(tiny_ckpt)) and seen[-1] == (len(tiny_ckpt),) * 2
    # A .part longer than the file (416 from the server) is dropped and fetched anew.
    (tmp_path / FN).unlink()
    (tmp_path / (FN + ".part")).write_bytes(tiny_ckpt + b"extra")
    with serve(files={FN: tiny_ckpt}) as srv:
        fetch("dinov2_vits14", tmp_path, url=srv.url(FN))
        assert (tmp_path / FN).read_bytes() == tiny_ckpt
        assert [r for _, r in srv.requests] == [f"bytes={len(tiny_ckpt) + 5}-", None]


def test_404_and_offline_name_the_url_and_the_manual_steps(tiny_ckpt: bytes) -> None:
    with serve(files={FN: tiny_ckpt}) as srv:
        code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url("nope.pth"))
    assert code == 1 and "HTTP 404" in out and srv.url("nope.pth") in out
    assert release_url("dinov2_vits14") in out and "--url file:///" in out
    assert not _wdir().exists() or not any(_wdir().iterdir())
    # Nothing listens on the server's port any more: what an offline machine sees.
    code, out = _cli("weights", "fetch", "dinov2_vits14", "--url", srv.url(FN))
    assert code == 1 and "are you offline?" in out and srv.url(FN) in out
    assert "$TORCH_HOME/hub/checkpoints" in out and "GEOLOC_WEIGHTS" in out


def test_a_hand_copied_file_is_recorded_through_a_file_url(
    tmp_path: Path, tiny_ckpt: bytes
) -> None:
    src = tmp_path / "copied.pth"
    src.write_bytes(tiny_ckpt)
    code, out = _cli("weights", "fetch", "dinov2_vits14_reg", "--url", src.as_uri())
    assert code == 0, out
    stored = _wdir() / "dinov2_vits14_reg4_pretrain.pth"
    assert stored.read_bytes() == tiny_ckpt and verify(stored).url == src.as_uri()


def test_fetch_then_the_extractor_by_name_with_no_other_setting(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, vits14_ckpt: bytes
) -> None:
    """Done-when of issue 17: a fresh data folder + `geoloc weights fetch` (local server) makes
    GEOLOC_EXTRACTOR=dinov2_vits14 work with no other setting."""
    from service.jobs.gallery import open_gallery
    from tests.gallery.conftest import make_university
    from worker.gallery.indexing import read_rgb

    assert not Path(get_settings().data_dir).exists()  # a fresh data folder
    with serve(files={f"dinov2/dinov2_vits14/{FN}": vits14_ckpt}) as srv:
        code, out = _cli("weights", "fetch", "dinov2_vits14",
                         "--url", srv.url(f"dinov2/dinov2_vits14/{FN}"))  # fmt: skip
        assert code == 0, out
    monkeypatch.setenv("GEOLOC_EXTRACTOR", "dinov2_vits14")
    make_university(tmp_path / "U", 3)
    code, out = _cli("index-gallery", str(tmp_path / "U"))
    assert code == 0, out
    assert "added 3" in out

    gallery = open_gallery(get_settings())
    assert gallery.extractor_name == "dinov2_vits14"
    ext = gallery.load_extractor()  # as localize/evaluate load it: found in the data folder
    assert ext.id.split(":")[1] == hashlib.sha256(vits14_ckpt).hexdigest()[:16]
    hit = gallery.search(ext.extract([read_rgb(gallery.image_path("0002"))]), k=1)[0][0]
    assert hit.tile_id == "0002" and hit.score == pytest.approx(1.0, abs=1e-4)


def test_torch_hub_and_hugging_face_caches_are_found(
    tmp_path: Path, vits14_model: DinoVisionTransformer, vits14_ckpt: bytes
) -> None:
    with pytest.raises(ExtractorError) as err:
        get_extractor("dinov2_vits14", weights_dir=tmp_path / "w")
    msg = str(err.value)
    assert "geoloc weights fetch dinov2_vits14" in msg and release_url("dinov2_vits14") in msg
    assert str(tmp_path / "torch-home" / "hub" / "checkpoints" / FN) in msg

    ims = _images(2)
    # Hugging Face snapshot (symlinked blob, as huggingface_hub lays it out), safetensors.
    from safetensors.torch import save_file

    repo = tmp_path / "hf-hub" / "models--facebook--dinov2-small"
    hf = _save_hf(vits14_model, tmp_path / "hf-src")
    sd = torch.load(hf / "pytorch_model.bin", weights_only=True)
    blobs = repo / "blobs"
    blobs.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in sd.items()}, str(blobs / "abc"))
    snap = repo / "snapshots" / "1234"
    snap.mkdir(parents=True)
    (snap / "model.safetensors").symlink_to(blobs / "abc")
    (snap / "config.json").write_text((hf / "config.json").read_text())
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("1234")
    v_hf = get_extractor("dinov2_vits14", image_size=28).extract(ims)

    # The torch-hub cache wins over the Hugging Face one and gives the same vectors.
    hub = tmp_path / "torch-home" / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    (hub / FN).write_bytes(vits14_ckpt)
    e_hub = get_extractor("dinov2_vits14", image_size=28)
    assert e_hub.id.split(":")[1] == hashlib.sha256(vits14_ckpt).hexdigest()[:16]
    np.testing.assert_allclose(e_hub.extract(ims), v_hf, atol=2e-3)

    # GEOLOC_WEIGHTS (an explicit path) overrides everything found.
    other = tmp_path / "other.safetensors"
    save_file({k: v.half().contiguous() for k, v in vits14_model.state_dict().items()}, str(other))
    e = get_extractor("dinov2_vits14", weights=other, image_size=28)
    assert e.id.split(":")[1] == hashlib.sha256(other.read_bytes()).hexdigest()[:16]
    np.testing.assert_allclose(e.extract(ims), v_hf, atol=2e-3)


def test_a_lone_hugging_face_file_and_a_hub_safetensors_file_load(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    model = _random_model(TINY, seed=2)
    ims = _images(2)
    ref = get_extractor("dinov2", weights=_save(model, tmp_path / "t.pth"), num_heads=2,
                        image_size=28).extract(ims)  # fmt: skip
    st = tmp_path / "t.safetensors"
    save_file(model.state_dict(), str(st))
    got = get_extractor("dinov2", weights=st, num_heads=2, image_size=28).extract(ims)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    hf = _save_hf(model, tmp_path / "hf")
    lone = tmp_path / "lone.bin"
    (hf / "pytorch_model.bin").rename(lone)
    got = get_extractor("dinov2", weights=lone, num_heads=2, image_size=28).extract(ims)
    np.testing.assert_allclose(got, ref, atol=1e-5)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(ExtractorError, match="cannot read safetensors file"):
        get_extractor("dinov2", weights=bad)


def test_an_unrecorded_file_in_the_weights_folder_is_refused(
    tmp_path: Path, tiny_ckpt: bytes
) -> None:
    (tmp_path / FN).write_bytes(tiny_ckpt)
    with pytest.raises(ExtractorError, match="cannot be verified"):
        get_extractor("dinov2_vits14", weights_dir=tmp_path)


def _save(model: DinoVisionTransformer, path: Path) -> Path:
    torch.save(model.state_dict(), path)
    return path


def test_a_second_concurrent_fetch_into_the_same_folder_is_refused(
    tmp_path: Path, tiny_ckpt: bytes
) -> None:
    import fcntl
    import os

    tmp_path.mkdir(exist_ok=True)
    fd = os.open(tmp_path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # what a running fetch holds
        with serve(files={FN: tiny_ckpt}) as srv:
            with pytest.raises(ExtractorError, match="another `geoloc weights fetch`"):
                fetch("dinov2_vits14", tmp_path, url=srv.url(FN))
            assert srv.requests == [] and not (tmp_path / (FN + ".part")).exists()
    finally:
        os.close(fd)
    with serve(files={FN: tiny_ckpt}) as srv:
        assert fetch("dinov2_vits14", tmp_path, url=srv.url(FN))[1]
