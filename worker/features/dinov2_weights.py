"""Load DINOv2 weights from local files, in either of the two published layouts.

* torch-hub release: one ``dinov2_<arch>[_reg4]_pretrain.pth`` state dict (our ``vit.py`` names),
  or the same tensors in a ``.safetensors`` file.
* Hugging Face ``transformers`` ``Dinov2Model`` / ``Dinov2WithRegistersModel`` directory:
  ``config.json`` plus ``model.safetensors`` or ``pytorch_model.bin``; keys are mapped to the hub
  names (a lone HF-named weights file is recognised by its keys and mapped too).

With no explicit path, :func:`find_weights` looks, in order, in the fetched-weights folder
(``geoloc weights fetch``; every use is verified against the recorded size and SHA-256), the
torch-hub cache (``$TORCH_HOME/hub/checkpoints``) and the Hugging Face hub cache
(``models--facebook--dinov2-*/snapshots/*``). Loading itself never downloads anything.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import torch
from torch import Tensor

from worker.features.base import ExtractorError
from worker.features.vit import VARIANTS, ViTConfig
from worker.features.weights_store import (
    RELEASE_URL,
    hub_filename,
    manual_steps,
    sidecar_path,
    verify,
)

HF_NAMES = {"vits14": "small", "vitb14": "base", "vitl14": "large", "vitg14": "giant"}
__all__ = ["RELEASE_URL", "hub_filename", "find_weights", "load_weights", "hf_to_hub"]


def hf_repo(arch: str, registers: bool) -> str:
    return f"facebook/dinov2{'-with-registers' if registers else ''}-{HF_NAMES[arch]}"


def _what_to_provide(arch: str | None, registers: bool) -> str:
    if arch is None:
        return (
            "a DINOv2 torch-hub checkpoint (dinov2_<arch>_pretrain.pth from the DINOv2 release) "
            "or a Hugging Face Dinov2Model directory (config.json + weights)"
        )
    fn = hub_filename(arch, registers)
    return (
        f"{fn} from the DINOv2 release ({RELEASE_URL}/dinov2_{arch}/{fn}) or a directory "
        f"holding the Hugging Face {hf_repo(arch, registers)} files (config.json + "
        "model.safetensors or pytorch_model.bin)"
    )


def torch_hub_checkpoints() -> Path:
    """``$TORCH_HOME/hub/checkpoints`` (default ``~/.cache/torch``), where torch.hub saves."""
    return Path(torch.hub.get_dir()) / "checkpoints"


def hf_hub_cache() -> Path:
    """The Hugging Face hub cache, resolved from the environment as ``huggingface_hub`` does."""
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):  # the second is the older name
        if os.environ.get(var):
            return Path(os.environ[var]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    xdg = os.environ.get("XDG_CACHE_HOME") or "~/.cache"
    return Path(xdg).expanduser() / "huggingface" / "hub"


def _hf_snapshot(arch: str, registers: bool) -> Path | None:
    repo = hf_hub_cache() / ("models--" + hf_repo(arch, registers).replace("/", "--"))
    snaps = repo / "snapshots"
    if not snaps.is_dir():
        return None

    def usable(d: Path) -> bool:
        return (d / "config.json").is_file() and any(
            (d / f).is_file() for f in ("model.safetensors", "pytorch_model.bin")
        )

    ref = repo / "refs" / "main"
    if ref.is_file() and usable(snaps / ref.read_text().strip()):
        return snaps / ref.read_text().strip()
    found = sorted((d for d in snaps.iterdir() if usable(d)), key=lambda d: d.stat().st_mtime)
    return found[-1] if found else None


def find_weights(arch: str, registers: bool, weights_dir: Path | None) -> tuple[Path | None, str]:
    """The first local checkpoint for ``arch``: fetched, torch-hub cache, Hugging Face cache.

    Returns (path or None, a sentence naming the places looked in).
    """
    fn = hub_filename(arch, registers)
    places = []
    if weights_dir is not None:
        fetched = Path(weights_dir) / fn
        if fetched.exists():
            return fetched, ""
        places.append(str(fetched))
    hub = torch_hub_checkpoints() / fn
    if hub.is_file():
        return hub, ""
    places.append(str(hub))
    snap = _hf_snapshot(arch, registers)
    if snap is not None:
        return snap, ""
    places.append(str(hf_hub_cache() / ("models--" + hf_repo(arch, registers).replace("/", "--"))))
    return None, "looked in " + ", ".join(places)


@dataclass(frozen=True)
class LoadedWeights:
    state_dict: dict[str, Tensor]  # hub key names
    config: ViTConfig
    files: tuple[Path, ...]
    layout: str  # "hub" | "hf"
    verified_sha256: str | None = None  # set when a fetched file was just verified

    @property
    def sha256(self) -> str:
        return self.verified_sha256 or hash_files(self.files)


def hash_files(files: tuple[Path, ...]) -> str:
    """sha256 over the files' bytes (GBs for ViT-g: cached per path, size and mtime)."""
    stats = tuple((str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns) for f in files)
    return _hash_files(stats)


@lru_cache(maxsize=16)
def _hash_files(stats: tuple[tuple[str, int, int], ...]) -> str:
    h = hashlib.sha256()
    for path, _, _ in stats:
        with open(path, "rb") as fh:
            while chunk := fh.read(1 << 22):
                h.update(chunk)
    return h.hexdigest()


def load_weights(
    path: Path | None,
    arch: str | None,
    registers: bool,
    num_heads: int | None = None,
    weights_dir: Path | None = None,
) -> LoadedWeights:
    """Read the checkpoint at ``path`` (file or directory) for ``arch`` (None: any).

    ``path=None`` searches with :func:`find_weights` (``weights_dir``: fetched weights). A file
    with a ``geoloc weights fetch`` record beside it is verified (size, SHA-256) before use.
    """
    if path is None:
        if arch is None:
            raise ExtractorError(
                "the generic 'dinov2' extractor takes its architecture from the file: set "
                f"GEOLOC_WEIGHTS or pass --weights pointing to {_what_to_provide(None, False)}"
            )
        found, looked = find_weights(arch, registers, weights_dir)
        if found is None:
            name = f"dinov2_{arch}{'_reg' if registers else ''}"
            raise ExtractorError(
                f"DINOv2 {name} needs weights and none were found locally ({looked}). Run "
                f"`geoloc weights fetch {name}` (downloads {_release_url(arch, registers)}); "
                f"offline, {manual_steps(name, weights_dir)}. Or set GEOLOC_WEIGHTS / pass "
                f"--weights pointing to {_what_to_provide(arch, registers)}"
            )
        path = found
        fetched = weights_dir is not None and found.parent == Path(weights_dir)
    else:
        fetched = False
    path = Path(path).expanduser()
    if not path.exists():
        raise ExtractorError(
            f"weights path {path} does not exist; provide {_what_to_provide(arch, registers)}"
        )
    if path.is_dir() and (path / "config.json").is_file():
        loaded = _load_hf(path, num_heads)
    else:
        file = _hub_file(path, arch, registers)
        digest = None
        if fetched or sidecar_path(file).exists():
            digest = verify(file).sha256  # fetched: refuse a file changed (or unrecorded) since
        loaded = _load_hub(file, num_heads)
        if digest is not None:
            loaded = replace(loaded, verified_sha256=digest)
    _check_arch(loaded, arch, registers)
    return loaded


def _release_url(arch: str, registers: bool) -> str:
    return f"{RELEASE_URL}/dinov2_{arch}/{hub_filename(arch, registers)}"


def _hub_file(path: Path, arch: str | None, registers: bool) -> Path:
    if path.is_file():
        return path
    if arch is not None and (path / hub_filename(arch, registers)).is_file():
        return path / hub_filename(arch, registers)
    candidates = sorted([*path.glob("*.pth"), *path.glob("*.safetensors")])
    if arch is None and len(candidates) == 1:
        return candidates[0]
    raise ExtractorError(
        f"no DINOv2 checkpoint found in {path}; provide {_what_to_provide(arch, registers)}"
    )


def _read_state(file: Path) -> dict[str, Tensor]:
    """A state dict from a ``.safetensors`` file or a torch pickle (``weights_only``)."""
    if file.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(file))
        except (SafetensorError, OSError, ValueError) as exc:
            raise ExtractorError(f"cannot read safetensors file {file}: {exc}") from exc
    return _torch_load(file)


def _torch_load(file: Path) -> dict[str, Tensor]:
    try:
        obj = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ExtractorError(f"cannot read checkpoint {file}: {exc}") from exc
    if not isinstance(obj, dict):
        raise ExtractorError(f"{file} does not hold a state dict")
    for key in ("teacher", "model", "state_dict"):  # training checkpoints wrap the weights
        if key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    return obj


def _strip(sd: dict[str, Tensor], prefixes: tuple[str, ...]) -> dict[str, Tensor]:
    out = {}
    for k, v in sd.items():
        for p in prefixes:
            if k.startswith(p):
                k = k[len(p) :]
        out[k] = v
    return out


def _load_hub(file: Path, num_heads: int | None) -> LoadedWeights:
    sd = _strip(_read_state(file), ("module.", "backbone."))
    if any(k.startswith(("embeddings.", "dinov2.embeddings.")) for k in sd):
        sd = hf_to_hub(sd)  # a Hugging Face weights file on its own (no config.json)
    # Chunked-block checkpoints (blocks.<chunk>.<i>.*) are flattened to blocks.<i>.*
    sd = {re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", k): v for k, v in sd.items()}
    sd = {k: v for k, v in sd.items() if not k.startswith(("dino_head", "ibot_head"))}
    for req in ("cls_token", "pos_embed", "patch_embed.proj.weight", "norm.weight"):
        if req not in sd:
            raise ExtractorError(f"{file} is not a DINOv2 backbone state dict (no {req!r})")
    return LoadedWeights(sd, _infer_config(sd, num_heads), (file,), "hub")


def _infer_config(sd: dict[str, Tensor], num_heads: int | None, **over: object) -> ViTConfig:
    d = sd["cls_token"].shape[-1]
    depth = 1 + max(int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k)))
    swiglu = "blocks.0.mlp.w12.weight" in sd
    hidden = sd["blocks.0.mlp.w3.weight" if swiglu else "blocks.0.mlp.fc1.weight"]
    hidden_dim = hidden.shape[1] if swiglu else hidden.shape[0]
    n_pos = sd["pos_embed"].shape[1] - 1
    grid = math.isqrt(n_pos)
    if grid * grid != n_pos:
        raise ExtractorError(f"pos_embed has {n_pos} patch positions, not a square grid")
    cfg_heads = int(over.pop("config_heads", 0) or 0)  # type: ignore[call-overload]
    heads = num_heads or cfg_heads or max(1, d // 64)
    cfg = dict(
        embed_dim=d,
        depth=depth,
        num_heads=heads,
        patch_size=sd["patch_embed.proj.weight"].shape[-1],
        num_registers=sd["register_tokens"].shape[1] if "register_tokens" in sd else 0,
        mlp_hidden=hidden_dim,
        swiglu=swiglu,
        pos_grid=grid,
        layerscale="blocks.0.ls1.gamma" in sd,
    )
    cfg.update(over)
    try:
        return ViTConfig(**cfg)  # type: ignore[arg-type]
    except ValueError as exc:
        raise ExtractorError(f"checkpoint shapes are inconsistent: {exc}") from exc


_HF_BLOCK = [
    (r"norm1\.", "norm1."),
    (r"norm2\.", "norm2."),
    (r"attention\.output\.dense\.", "attn.proj."),
    (r"layer_scale1\.lambda1", "ls1.gamma"),
    (r"layer_scale2\.lambda1", "ls2.gamma"),
    (r"mlp\.fc1\.", "mlp.fc1."),
    (r"mlp\.fc2\.", "mlp.fc2."),
    (r"mlp\.weights_in\.", "mlp.w12."),
    (r"mlp\.weights_out\.", "mlp.w3."),
]
_HF_TOP = {
    "embeddings.cls_token": "cls_token",
    "embeddings.mask_token": "mask_token",
    "embeddings.position_embeddings": "pos_embed",
    "embeddings.register_tokens": "register_tokens",
    "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
    "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
    "layernorm.weight": "norm.weight",
    "layernorm.bias": "norm.bias",
}


def hf_to_hub(sd: dict[str, Tensor]) -> dict[str, Tensor]:
    """Rename a ``transformers`` Dinov2Model state dict to the torch-hub key names."""
    sd = _strip(sd, ("dinov2.",))
    out: dict[str, Tensor] = {}
    qkv: dict[tuple[int, str], dict[str, Tensor]] = {}
    unknown = []
    for k, v in sd.items():
        if k in _HF_TOP:
            out[_HF_TOP[k]] = v
            continue
        m = re.match(r"encoder\.layer\.(\d+)\.(.*)$", k)
        if not m:
            if not k.startswith(("classifier.", "pooler.")):
                unknown.append(k)
            continue
        i, rest = int(m.group(1)), m.group(2)
        mq = re.match(r"attention\.attention\.(query|key|value)\.(weight|bias)$", rest)
        if mq:
            qkv.setdefault((i, mq.group(2)), {})[mq.group(1)] = v
            continue
        for pat, rep in _HF_BLOCK:
            if re.match(pat, rest):
                out[f"blocks.{i}.{re.sub(pat, rep, rest, count=1)}"] = v
                break
        else:
            unknown.append(k)
    if unknown:
        raise ExtractorError(f"unexpected keys in the Hugging Face checkpoint: {unknown[:5]}")
    for (i, kind), parts in qkv.items():
        if set(parts) != {"query", "key", "value"}:
            raise ExtractorError(f"layer {i}: incomplete query/key/value {kind}")
        out[f"blocks.{i}.attn.qkv.{kind}"] = torch.cat(
            [parts["query"], parts["key"], parts["value"]], dim=0
        )
    if out.get("mask_token") is not None and out["mask_token"].ndim == 1:
        out["mask_token"] = out["mask_token"][None]
    return out


def _load_hf(directory: Path, num_heads: int | None) -> LoadedWeights:
    try:
        config = json.loads((directory / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise ExtractorError(f"cannot read {directory / 'config.json'}: {exc}") from exc
    st, binf = directory / "model.safetensors", directory / "pytorch_model.bin"
    if st.is_file():
        file = st
    elif binf.is_file():
        file = binf
    else:
        raise ExtractorError(
            f"{directory} has config.json but no model.safetensors or pytorch_model.bin"
        )
    raw = _read_state(file)
    sd = hf_to_hub(raw)
    for req in ("cls_token", "pos_embed", "patch_embed.proj.weight", "norm.weight"):
        if req not in sd:
            raise ExtractorError(f"{file} is not a Dinov2Model checkpoint (no {req!r})")
    over: dict[str, object] = {"layer_norm_eps": float(config.get("layer_norm_eps", 1e-6))}
    if "num_attention_heads" in config:
        over["config_heads"] = int(config["num_attention_heads"])
    cfg = _infer_config(sd, num_heads, **over)
    return LoadedWeights(sd, cfg, (directory / "config.json", file), "hf")


def _check_arch(loaded: LoadedWeights, arch: str | None, registers: bool) -> None:
    if arch is None:
        return
    want, got = VARIANTS[arch], loaded.config
    if (got.embed_dim, got.depth) != (want.embed_dim, want.depth) or bool(
        got.num_registers
    ) != registers:
        raise ExtractorError(
            f"checkpoint {loaded.files[-1]} is embed_dim={got.embed_dim}, depth={got.depth}, "
            f"registers={got.num_registers}, not dinov2_{arch}{'_reg' if registers else ''}; "
            f"provide {_what_to_provide(arch, registers)}"
        )
