"""Fetched DINOv2 checkpoints: download (resumable), record and verify on every load.

``fetch(name, weights_dir)`` downloads the official release checkpoint of an extractor name
(``dinov2_vitb14``, ``dinov2_vits14_reg`` ...) into ``weights_dir`` under its torch-hub file name
(``dinov2_vitb14_pretrain.pth``) and writes a sidecar ``<file>.json`` with the size and the
SHA-256 *computed from the bytes received*. The DINOv2 release publishes no checksums, so none is
written down here that was not computed; ``sha256=`` pins one the user trusts (on a mismatch the
file is refused and removed). :func:`verify` checks size and SHA-256 against the sidecar; the
loader calls it every time a fetched file is used, and a changed file is refused.

An interrupted download leaves ``<file>.part``; the next ``fetch`` resumes it with an HTTP
``Range`` request (or starts over when the server does not honour ranges). ``url=`` takes a
mirror, including ``file:///path`` for a checkpoint copied by hand.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from worker.features.base import ExtractorError

RELEASE_URL = "https://dl.fbaipublicfiles.com/dinov2"
ARCHS = ("vits14", "vitb14", "vitl14", "vitg14")
NAMES = tuple(f"dinov2_{a}{r}" for a in ARCHS for r in ("", "_reg"))
_NAME = re.compile(r"^dinov2_(vit[sblg]14)(_reg4?)?$")
CHUNK = 1 << 20

ProgressFn = Callable[[int, int | None], None]  # (bytes done, total or None)


def parse_name(name: str) -> tuple[str, bool]:
    """(arch, registers) of ``dinov2_<arch>[_reg]`` (``_reg4``, the release's spelling, too)."""
    m = _NAME.match(name)
    if not m:
        raise ExtractorError(f"unknown DINOv2 checkpoint {name!r}; known: {', '.join(NAMES)}")
    return m.group(1), bool(m.group(2))


def canonical_name(name: str) -> str:
    arch, registers = parse_name(name)
    return f"dinov2_{arch}{'_reg' if registers else ''}"


def hub_filename(arch: str, registers: bool) -> str:
    """The release (and torch-hub cache) file name, e.g. ``dinov2_vits14_reg4_pretrain.pth``."""
    return f"dinov2_{arch}{'_reg4' if registers else ''}_pretrain.pth"


def release_url(name: str) -> str:
    """The URL torch.hub's ``dinov2_*`` entry points download for ``name``."""
    arch, registers = parse_name(name)
    return f"{RELEASE_URL}/dinov2_{arch}/{hub_filename(arch, registers)}"


def stored_path(weights_dir: Path, name: str) -> Path:
    arch, registers = parse_name(name)
    return Path(weights_dir) / hub_filename(arch, registers)


def sidecar_path(file: Path) -> Path:
    return file.with_name(file.name + ".json")


def part_path(file: Path) -> Path:
    return file.with_name(file.name + ".part")


def manual_steps(name: str, weights_dir: Path | None) -> str:
    url = release_url(name)
    fn = Path(url).name
    where = f" into {weights_dir}" if weights_dir is not None else ""
    return (
        f"on a machine with internet access download {url}, copy it here, then record it{where} "
        f"with `geoloc weights fetch {canonical_name(name)} --url file:///path/to/{fn}` "
        f"(optionally with --sha256 of a checksum you trust), or point GEOLOC_WEIGHTS at the "
        f"file, or put it in the torch-hub cache ($TORCH_HOME/hub/checkpoints/{fn})"
    )


@dataclass(frozen=True)
class StoredWeights:
    name: str
    path: Path
    size: int
    sha256: str
    url: str
    pinned: bool  # the user's --sha256 matched at download


def _sha256_file(file: Path) -> str:
    """Hashed afresh each time: an in-place edit can keep the size and the mtime's tick."""
    h = hashlib.sha256()
    with open(file, "rb") as fh:
        while block := fh.read(1 << 22):
            h.update(block)
    return h.hexdigest()


def read_record(file: Path) -> dict | None:
    side = sidecar_path(file)
    if not side.is_file():
        return None
    try:
        rec = json.loads(side.read_text())
        int(rec["size"]), str(rec["sha256"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ExtractorError(f"cannot read the weights record {side}: {exc}") from exc
    return rec


def verify(file: Path) -> StoredWeights:
    """Check ``file`` against its sidecar record (size, then SHA-256); raise if it differs."""
    file = Path(file)
    rec = read_record(file)
    name = f"{file.name}"
    if rec is None:
        raise ExtractorError(
            f"{file} has no record {sidecar_path(file).name} (size and SHA-256), so it cannot be "
            "verified; record it with `geoloc weights fetch NAME --url file://<path>` or remove it"
        )
    name = str(rec.get("name", name))
    again = f"remove it and run `geoloc weights fetch {name}` again (or `--force`)"
    if not file.is_file():
        raise ExtractorError(f"{file} is recorded but missing; run `geoloc weights fetch {name}`")
    size = file.stat().st_size
    if size != int(rec["size"]):
        raise ExtractorError(
            f"{file} changed since it was fetched: {size} bytes, recorded {rec['size']}; {again}"
        )
    digest = _sha256_file(file)
    if digest != rec["sha256"]:
        raise ExtractorError(
            f"{file} changed since it was fetched: SHA-256 {digest}, recorded {rec['sha256']}; "
            f"{again}"
        )
    return StoredWeights(name, file, size, digest, str(rec.get("url", "")), bool(rec.get("pinned")))


def _write_record(file: Path, rec: dict) -> None:
    side = sidecar_path(file)
    tmp = side.with_name(side.name + ".tmp")
    with open(tmp, "w") as fh:
        json.dump(rec, fh, indent=2, sort_keys=True)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, side)


def _remove(*paths: Path) -> None:
    for p in paths:
        p.unlink(missing_ok=True)


def _check_pin(sha256: str | None) -> str | None:
    if sha256 is None:
        return None
    pin = sha256.strip().lower()
    if not re.fullmatch(r"[0-9a-f]{64}", pin):
        raise ExtractorError(f"--sha256 must be 64 hex digits, got {sha256!r}")
    return pin


def fetch(
    name: str,
    weights_dir: Path,
    url: str | None = None,
    sha256: str | None = None,
    force: bool = False,
    progress: ProgressFn | None = None,
    timeout: float = 60.0,
) -> tuple[StoredWeights, bool]:
    """Download ``name`` into ``weights_dir`` (resuming a ``.part``); returns (record, fetched).

    ``fetched`` is False when a verified copy was already there. Raises :class:`ExtractorError`
    with the URL and the manual steps when the download cannot be made or is refused.
    """
    name = canonical_name(name)
    pin = _check_pin(sha256)
    weights_dir = Path(weights_dir)
    weights_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(weights_dir, os.O_RDONLY)
    try:
        try:  # one fetch at a time per folder: two writers would interleave one .part
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise ExtractorError(
                f"another `geoloc weights fetch` is writing to {weights_dir}; wait for it to end"
            ) from exc
        return _fetch_locked(name, weights_dir, url, pin, force, progress, timeout)
    finally:
        os.close(fd)  # releases the lock


def _fetch_locked(
    name: str,
    weights_dir: Path,
    url: str | None,
    pin: str | None,
    force: bool,
    progress: ProgressFn | None,
    timeout: float,
) -> tuple[StoredWeights, bool]:
    dest = stored_path(weights_dir, name)
    part = part_path(dest)
    src = url or release_url(name)
    if force:
        _remove(dest, sidecar_path(dest), part)
    elif dest.exists():
        try:
            have = verify(dest)
        except ExtractorError as exc:
            raise ExtractorError(f"{exc}. Nothing was downloaded.") from exc
        if pin is not None and have.sha256 != pin:
            _remove(dest, sidecar_path(dest))
            raise ExtractorError(
                f"{dest} has SHA-256 {have.sha256}, not the pinned {pin}: refused and removed"
            )
        return have, False

    digest, size = _download(src, part, progress, timeout, name, weights_dir)
    if pin is not None and digest != pin:
        _remove(part)
        raise ExtractorError(
            f"the file from {src} has SHA-256 {digest}, not the pinned {pin}: refused and removed"
        )
    os.replace(part, dest)
    rec = {
        "name": name,
        "file": dest.name,
        "url": src,
        "size": size,
        "sha256": digest,
        "sha256_source": "pinned with --sha256 and matched" if pin else "computed at download",
        "pinned": pin is not None,
        "fetched_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    _write_record(dest, rec)
    return StoredWeights(name, dest, size, digest, src, pin is not None), True


def _open(src: str, offset: int, timeout: float):  # type: ignore[no-untyped-def]
    headers = {"User-Agent": "geoloc-weights"}
    if offset:
        headers["Range"] = f"bytes={offset}-"
    return urllib.request.urlopen(urllib.request.Request(src, headers=headers), timeout=timeout)


def _download(
    src: str,
    part: Path,
    progress: ProgressFn | None,
    timeout: float,
    name: str,
    weights_dir: Path,
) -> tuple[str, int]:
    """Stream ``src`` into ``part`` (resuming it); returns (sha256 of the whole file, size)."""
    offset = part.stat().st_size if part.is_file() else 0
    try:
        try:
            resp = _open(src, offset, timeout)
        except urllib.error.HTTPError as exc:
            if exc.code != 416 or not offset:
                raise
            _remove(part)  # the .part is not a prefix the server can continue: start over
            offset = 0
            resp = _open(src, 0, timeout)
    except urllib.error.HTTPError as exc:
        raise ExtractorError(
            f"download of {src} failed: HTTP {exc.code} {exc.reason}; check the name or --url. "
            f"Manually: {manual_steps(name, weights_dir)}"
        ) from exc
    except (urllib.error.URLError, OSError, ValueError) as exc:
        reason = getattr(exc, "reason", exc)
        raise ExtractorError(
            f"cannot download {src} ({reason}); are you offline? "
            f"Manually: {manual_steps(name, weights_dir)}"
        ) from exc

    with resp:
        status = getattr(resp, "status", None) or getattr(resp, "code", None)
        content_range = resp.headers.get("Content-Range", "")
        resuming = offset > 0 and status == 206 and content_range.startswith(f"bytes {offset}-")
        if not resuming:
            offset = 0  # the server sent the whole file
        length = resp.headers.get("Content-Length")
        total = offset + int(length) if length is not None and length.isdigit() else None
        h = hashlib.sha256()
        if resuming:
            with open(part, "rb") as fh:
                while block := fh.read(1 << 22):
                    h.update(block)
        done = offset
        if progress is not None:
            progress(done, total)
        try:
            with open(part, "ab" if resuming else "wb") as fh:
                while block := resp.read(CHUNK):
                    fh.write(block)
                    h.update(block)
                    done += len(block)
                    if progress is not None:
                        progress(done, total)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise ExtractorError(
                f"download of {src} interrupted after {done} bytes ({exc}); {part} is kept: "
                f"run the same command again to resume"
            ) from exc
    if total is not None and done != total:
        raise ExtractorError(
            f"download of {src} interrupted after {done} of {total} bytes; {part} is kept: "
            "run the same command again to resume"
        )
    return h.hexdigest(), done


@dataclass(frozen=True)
class WeightsStatus:
    name: str
    path: Path
    state: str  # "verified" | "changed" | "unrecorded" | "partial" | "absent"
    detail: str


def list_weights(weights_dir: Path) -> list[WeightsStatus]:
    """The state of every known checkpoint in ``weights_dir`` (verifying the present ones)."""
    out = []
    for name in NAMES:
        file = stored_path(Path(weights_dir), name)
        part = part_path(file)
        if file.exists():
            try:
                rec = verify(file)
            except ExtractorError as exc:
                state = "changed" if sidecar_path(file).is_file() else "unrecorded"
                out.append(WeightsStatus(name, file, state, str(exc)))
                continue
            how = "pinned" if rec.pinned else "computed at download"
            detail = f"{rec.size} bytes, sha256 {rec.sha256} ({how})"
            out.append(WeightsStatus(name, file, "verified", detail))
        elif part.exists():
            got = part.stat().st_size
            detail = f"{got} bytes downloaded; `geoloc weights fetch {name}` resumes"
            out.append(WeightsStatus(name, file, "partial", detail))
        else:
            out.append(WeightsStatus(name, file, "absent", release_url(name)))
    return out
