"""Hypothesis strategies of hostile and broken input (issue 26 item 3), one place for the test
and the bench.

Each strategy draws a *case* that :mod:`fuzz_harness` sends to the API and, when the API
accepts it, hands to the step a worker would run on it. A case is a valid input with zero to a
few *faults* drawn from a list, so that a good share is accepted and reaches the worker side,
and the rest is refused for one reason that the answer must name:

* :func:`upload_cases` / :func:`form_cases`: the zip of ``POST /jobs`` (nesting, empty,
  duplicate, directory, traversal, absolute, very long, non-UTF-8 and symlink members, bombs
  within the harness's small caps, non-zip bytes, forged headers, other compression methods)
  with images from :func:`image_bytes` (valid PNG/JPEG made with cv2, truncated, wrong magic,
  empty, huge declared dimensions, EXIF orientation segments: the one EXIF field the code reads,
  as OpenCV applies it when ingest decodes); and the multipart form around it;
* :func:`options_cases`: the ``options`` field, every row of ``worker.options.OPTIONS`` with
  values of every JSON type, out of bounds, NaN/Infinity as strings and as (non-standard) JSON
  tokens, numbers that overflow a float, nested objects and arrays, unknown keys, the
  ``prior`` and ``extent_factors`` shapes;
* :func:`evaluation_cases`: University-1652 and SUES-200 folders for ``POST /evaluations``
  with missing, extra or misplaced folders, broken or absent ground truth and tile CSV, empty
  scenes, non-image files and odd file names, and the JSON body around the path.

Strategies only build values (bytes, trees, text); nothing here touches the API. Imported as
``fuzz_strategies`` (tests/service is on ``sys.path`` through its conftest, and through
bench/fuzz_inputs.py): bench -> tests -> product, never back.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import stat
import struct
import zipfile
import zlib
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Literal

from hypothesis import strategies as st

from worker.options import OPTIONS, PRIOR_MAX_RADIUS_M, Option

# --- JSON text with tokens json.dumps cannot write -------------------------------------------


@dataclass(frozen=True)
class Raw:
    """A JSON token written verbatim: ``NaN``, ``Infinity``, ``1e999``, a 400-digit number."""

    text: str


def to_json(value: Any) -> str:
    """JSON text of ``value``; :class:`Raw` tokens go in as they are, strings are escaped as
    ``json.dumps`` does (so a lone surrogate arrives as ``\\udXXX``)."""
    if isinstance(value, Raw):
        return value.text
    if isinstance(value, dict):
        items = (f"{json.dumps(str(k))}: {to_json(v)}" for k, v in value.items())
        return "{" + ", ".join(items) + "}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(to_json(v) for v in value) + "]"
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    return json.dumps(value)


# Numbers no float holds, and the non-standard constants the API must refuse.
RAW_NUMBERS = [Raw("NaN"), Raw("Infinity"), Raw("-Infinity"), Raw("1e999"), Raw("-1e999"),
               Raw("1E400"), Raw("9" * 400), Raw("-" + "9" * 400), Raw("9" * 5000),
               Raw("1e-400"), Raw("-0.0"), Raw("0.0e0")]
# Valid JSON numbers that no float holds (float() raises OverflowError or gives inf), and
# the non-standard tokens.
OVERFLOWING = [10**400, -(10**400), 2**1024, Raw("1e999"), Raw("-1e999"), Raw("NaN"),
               Raw("Infinity")]
SPECIAL_STRINGS = ["NaN", "nan", "inf", "-inf", "Infinity", "-Infinity", "1e999", "auto", "",
                   "0", "1", "true", "null", "\udc80", "\ud800x", "\x00", "é" * 3, "a" * 200]

json_scalars = (st.none() | st.booleans() | st.integers() | st.sampled_from(RAW_NUMBERS)
                | st.floats(allow_nan=False, allow_infinity=False)
                | st.sampled_from(SPECIAL_STRINGS) | st.text(max_size=20))
any_json = st.recursive(json_scalars, lambda inner: st.lists(inner, max_size=4)
                        | st.dictionaries(st.text(max_size=8), inner, max_size=4),
                        max_leaves=8)


def faults(names: list[str], max_faults: int = 3) -> st.SearchStrategy[list[str]]:
    """Which faults a case gets: none in about a third of the cases."""
    return st.integers(0, 2).flatmap(
        lambda none: st.just([]) if none == 0 else st.lists(st.sampled_from(names), min_size=1,
                                                            max_size=max_faults))


# --- job options ------------------------------------------------------------------------------


def valid_value(o: Option) -> st.SearchStrategy[Any]:
    """A value the option accepts (its bounds, choices and specials)."""
    specials = [st.sampled_from(list(o.special))] if o.special else []
    lo, hi = o.min, o.max
    if o.kind == "int":
        return st.one_of(st.integers(int(lo or 0), int(hi or 10**6)),
                         st.sampled_from([int(lo or 0), int(hi or 10**6)]), *specials)
    if o.kind == "float":
        return st.one_of(st.floats(lo or 0.0, hi or 1e6), st.sampled_from([lo or 0.0, hi or 1e6]),
                         st.integers(math.ceil(lo or 0), math.floor(hi or 10**6)), *specials)
    if o.kind == "floats":
        return st.lists(st.floats(lo or 0.0, hi or 1.0), min_size=1, max_size=o.max_items or 1)
    if o.kind == "choice":
        return st.sampled_from(o.choices)
    if o.kind == "str":
        return st.sampled_from(["offline", "dinov2_vitb14"]) | st.text(min_size=1,
                                                                         max_size=o.max_length)
    if o.kind == "bool":
        return st.booleans()
    return st.fixed_dictionaries({"lat": st.floats(-90, 90), "lon": st.floats(-180, 180),
                                  "radius_m": st.floats(1e-3, PRIOR_MAX_RADIUS_M)})


def _numbers_near(lo: float | None, hi: float | None, integer: bool) -> st.SearchStrategy[Any]:
    lo = -1e6 if lo is None else lo
    hi = 1e6 if hi is None else hi
    # Past int64, and past any float (10**400 is valid JSON; float() of it overflows).
    edges = [lo, hi, lo - 1, hi + 1, lo - 1e-9, hi + 1e-9, 0, -1, 2**31, 2**63, -(2**63),
             10**30, 2**1024, 10**400, -(10**400)]
    inner = (st.integers(int(lo) - 3, int(hi) + 3) if integer
             else st.floats(lo - 1, hi + 1, allow_nan=False))
    return (inner | st.sampled_from(edges) | st.integers(int(lo) - 3, int(hi) + 3)
            | st.floats(allow_nan=False, allow_infinity=False))


def hostile_value(o: Option) -> st.SearchStrategy[Any]:
    """Values for one option: at and past the bounds, every JSON type, NaN/Infinity as tokens
    and as strings, numbers no float holds, and the shapes the option is not."""
    generic = st.one_of(any_json, st.sampled_from(RAW_NUMBERS), st.sampled_from(SPECIAL_STRINGS))
    kinds: list[st.SearchStrategy[Any]] = []
    if o.kind in ("int", "float"):
        near = _numbers_near(o.min, o.max, o.kind == "int")
        kinds += [near, st.sampled_from(OVERFLOWING), near.map(str), near.map(lambda v: [v]),
                  near.map(lambda v: {"value": v})]
    elif o.kind == "floats":
        item = _numbers_near(o.min, o.max, False) | st.sampled_from(RAW_NUMBERS) | json_scalars
        kinds += [st.lists(item, max_size=(o.max_items or 1) + 3),
                  st.lists(st.sampled_from(OVERFLOWING), min_size=1, max_size=2),
                  st.lists(st.lists(item, max_size=3), max_size=3),
                  _numbers_near(o.min, o.max, False),
                  st.lists(_numbers_near(o.min, o.max, False), max_size=8).map(
                      lambda xs: ",".join(map(str, xs))),
                  st.just([]), st.just({"0": 1.0})]
    elif o.kind == "choice":
        kinds += [st.sampled_from(o.choices).map(str.upper),
                  st.sampled_from(o.choices).map(lambda c: [c]),
                  st.sampled_from(o.choices).map(lambda c: c + " ")]
    elif o.kind == "str":
        kinds += [st.just("x" * ((o.max_length or 10) + 1)), st.just(""), st.just(["offline"]),
                  st.sampled_from(["\udc80", "\ud800", "ok\udfff"])]  # lone surrogates
    elif o.kind == "bool":
        kinds += [st.sampled_from([0, 1, "true", "false", [True], {"v": True}])]
    elif o.kind == "prior":
        kinds += [priors()]
    return generic | st.one_of(*kinds)  # half of the draws of any type, half of its own


@st.composite
def priors(draw: st.DrawFn) -> Any:
    """Objects near ``{"lat", "lon", "radius_m"}``: members missing, extra, of any type."""
    number = (_numbers_near(-180, 180, False) | st.sampled_from(RAW_NUMBERS) | json_scalars
              | st.sampled_from([0, 1e-300, PRIOR_MAX_RADIUS_M, PRIOR_MAX_RADIUS_M + 1, -1]))
    if draw(st.integers(0, 9)) == 0:
        return draw(st.lists(number, max_size=4) | st.text(max_size=30)
                    | st.just("30.5,114.2,500"))
    prior: dict[str, Any] = {}
    for key in ("lat", "lon", "radius_m"):
        if draw(st.integers(0, 9)):
            prior[key] = draw(number)
    if not draw(st.integers(0, 5)):
        prior[draw(st.sampled_from(["LAT", "extra", "radius", ""]))] = draw(number)
    return prior


UNKNOWN_KEYS = ["View", "top-k", "reuse", "heights", "__proto__", "prior.lat", "views ", "",
                "options", "mode\x00", "\udc80"]


@st.composite
def option_dicts(draw: st.DrawFn, max_options: int = 6) -> dict[str, Any]:
    """Valid options, then faults: a hostile value, an unknown key, a key twice."""
    opts = {o.name: draw(valid_value(o))
            for o in draw(st.lists(st.sampled_from(OPTIONS), max_size=max_options))}
    for fault in draw(faults(["value", "value", "value", "unknown"], max_faults=2)):
        if fault == "value":
            o = draw(st.sampled_from(OPTIONS))
            opts[o.name] = draw(hostile_value(o))
        else:
            opts[draw(st.sampled_from(UNKNOWN_KEYS) | st.text(max_size=12))] = draw(any_json)
    return opts


@st.composite
def options_text(draw: st.DrawFn, max_options: int = 6) -> str:
    """The ``options`` form field: mostly a JSON object of options, sometimes anything."""
    roll = draw(st.integers(0, 19))
    if roll == 0:  # not an object at all
        return to_json(draw(any_json))
    if roll == 1:  # not JSON, or too deep, or a raw token alone
        return draw(st.sampled_from([
            "{", "}", "{'views': 3}", '{"views": 3,}', "NaN", "[" * 30 + "]" * 30,
            '{"a":' * 25 + "1" + "}" * 25, "\ufeff{}", '{"views": 3} x', " ", "null",
            '{"views": 3, "views": 4000}', '{"views": 3}\x00',
        ]) | st.text(max_size=40))
    return to_json(draw(option_dicts(max_options)))


@dataclass(frozen=True)
class OptionsCase:
    """POST /jobs with a good zip and this ``options`` field (None: field left out)."""

    options: str | None
    as_bytes: bytes | None = None  # the field's raw bytes instead (invalid UTF-8)


@st.composite
def options_cases(draw: st.DrawFn) -> OptionsCase:
    """Half: one option with a hostile value, every row of the table in turn; half: a set of
    options with faults, or not JSON at all."""
    if not draw(st.integers(0, 29)):
        return OptionsCase(None)
    if not draw(st.integers(0, 29)):
        return OptionsCase(None, as_bytes=b'{"extractor": "\xff\xfe", "views": 3}')
    if draw(st.booleans()):
        o = draw(st.sampled_from(OPTIONS))
        return OptionsCase(to_json({o.name: draw(hostile_value(o) | valid_value(o))}))
    return OptionsCase(draw(options_text()))


# --- images -----------------------------------------------------------------------------------


@lru_cache(maxsize=512)
def encoded_image(ext: str, width: int, height: int, channels: int, seed: int,
                  deep: bool = False) -> bytes:
    """A real image encoded by OpenCV (cached: drawing many examples stays cheap)."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    dtype, top = (np.uint16, 65535) if deep and ext == ".png" else (np.uint8, 255)
    shape = (height, width) if channels == 1 else (height, width, channels)
    img = rng.integers(0, top, shape, dtype=dtype)
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


@st.composite
def good_image(draw: st.DrawFn) -> bytes:
    """A real small JPEG or PNG."""
    ext = draw(st.sampled_from([".jpg", ".png"]))
    return encoded_image(ext, draw(st.integers(8, 40)), draw(st.integers(8, 40)),
                         draw(st.sampled_from([1, 3, 3])), draw(st.integers(0, 15)))


def _png_chunk(kind: bytes, data: bytes, good_crc: bool = True) -> bytes:
    crc = zlib.crc32(kind + data) if good_crc else 0
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def png_with_size(png: bytes, width: int, height: int, good_crc: bool) -> bytes:
    """The PNG with its IHDR declaring width x height (the pixel data left as it was)."""
    ihdr = struct.pack(">II", width, height) + png[24:29]
    return png[:8] + _png_chunk(b"IHDR", ihdr, good_crc) + png[33:]


def jpeg_with_size(jpg: bytes, width: int, height: int) -> bytes:
    """The JPEG with its first SOF declaring width x height."""
    out = bytearray(jpg)
    for marker in (b"\xff\xc0", b"\xff\xc2", b"\xff\xc1"):
        pos = out.find(marker)
        if pos > 0:
            out[pos + 5:pos + 9] = struct.pack(">HH", height & 0xFFFF, width & 0xFFFF)
            break
    return bytes(out)


def exif_segment(orientation: int, byte_order: Literal["II", "MM"], variant: int) -> bytes:
    """An APP1 Exif segment with one IFD entry, Orientation (0x0112); ``variant`` breaks it:
    0 as it should be, 1 IFD offset past the end, 2 cut short, 3 entry count lying, 4 wrong
    type of the tag, 5 length field lying."""
    e = "<" if byte_order == "II" else ">"
    ifd_offset = 8 if variant != 1 else 0x7FFFFFF0
    count = 1 if variant != 3 else 0xFFFF
    typ = 3 if variant != 4 else 2  # SHORT; 2 is ASCII
    tiff = byte_order.encode() + struct.pack(e + "HI", 42, ifd_offset)
    tiff += struct.pack(e + "H", count) + struct.pack(e + "HHIHH", 0x0112, typ, 1,
                                                      orientation & 0xFFFF, 0)
    tiff += struct.pack(e + "I", 0)
    body = b"Exif\0\0" + tiff
    if variant == 2:
        body = body[:len(body) // 2]
    length = len(body) + 2 if variant != 5 else len(body) + 200
    return b"\xff\xe1" + struct.pack(">H", min(length, 0xFFFF)) + body


ImageKind = Literal["valid", "truncated", "wrong_magic", "empty", "huge", "small_header",
                    "exif", "corrupt", "junk_after", "magic_only", "text", "random"]


@st.composite
def image_bytes(draw: st.DrawFn) -> bytes:
    """A file a client may call an image: mostly real PNG/JPEG, else broken in one way."""
    ext = draw(st.sampled_from([".jpg", ".png"]))
    channels = draw(st.sampled_from([1, 3, 3, 4] if ext == ".png" else [1, 3, 3]))
    width, height = draw(st.integers(1, 48)), draw(st.integers(1, 48))
    img = encoded_image(ext, width, height, channels, draw(st.integers(0, 7)),
                        deep=draw(st.integers(0, 9)) == 0)
    kind: ImageKind = draw(st.sampled_from([
        "valid", "valid", "valid", "valid", "truncated", "wrong_magic", "empty", "huge",
        "small_header", "exif", "exif", "corrupt", "junk_after", "magic_only", "text", "random"]))
    if kind == "valid":
        return img
    if kind == "truncated":
        return img[:draw(st.integers(0, len(img) - 1))]
    if kind == "wrong_magic":
        other = draw(st.sampled_from([b"GIF89a", b"\x89PNX", b"\xff\xd8\x00", b"BM", b"\0\0\0\0",
                                      b"\x89PNG\r\n\x1a\n" if ext == ".jpg" else b"\xff\xd8\xff"]))
        return other + img[len(other):]
    if kind == "empty":
        return b""
    if kind in ("huge", "small_header"):
        big = kind == "huge"
        w = draw(st.sampled_from([0, 1, 65535, 2**31 - 1, 2**32 - 1, 20000]) if big
                 else st.integers(0, 1200))
        h = draw(st.sampled_from([0, 1, 65535, 2**31 - 1, 20000]) if big else st.integers(0, 1200))
        if ext == ".png":
            return png_with_size(img, w, h, good_crc=draw(st.booleans()))
        return jpeg_with_size(img, w, h)
    if kind == "exif":
        if ext == ".png":  # PNG carries EXIF in an eXIf chunk
            seg = exif_segment(draw(st.integers(0, 9)), "MM", draw(st.integers(0, 5)))
            return img[:33] + _png_chunk(b"eXIf", seg[10:]) + img[33:]
        seg = exif_segment(draw(st.integers(0, 9) | st.integers(0, 65535)),
                           draw(st.sampled_from(["II", "MM"])), draw(st.integers(0, 5)))
        return img[:2] + seg + img[2:]
    if kind == "corrupt":
        out = bytearray(img)
        for _ in range(draw(st.integers(1, 8))):
            out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
        return bytes(out)
    if kind == "junk_after":
        return img + draw(st.binary(max_size=64))
    if kind == "magic_only":
        return draw(st.sampled_from([b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff\xd9",
                                     b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR"]))
    if kind == "text":
        return draw(st.sampled_from([b"hello", b"<html>", b"\xef\xbb\xbfnot an image"]))
    return draw(st.binary(min_size=1, max_size=128))


# --- zip archives -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Member:
    name: str | bytes  # bytes: the raw name as stored (need not be UTF-8)
    data: bytes = b""
    kind: Literal["file", "dir", "symlink", "dir_attr"] = "file"
    method: int = zipfile.ZIP_STORED
    utf8_flag: bool = False  # for raw names: claim UTF-8 (bit 11) whatever the bytes


IMAGE_EXTS = ["jpg", "JPG", "jpeg", "png", "PNG", "Jpeg"]
OTHER_EXTS = ["txt", "", "gif", "zip", "jpg.exe", "jpgx", "png ", "exe"]
HOSTILE_NAMES = ["../x.jpg", "a/../../y.png", "/abs.jpg", "//srv/x.jpg", "C:/x.jpg", "c:x.png",
                 "a\\b.jpg", "..\\x.jpg", "x\x00.jpg", "..", "../", "x/.."]
ODD_NAMES = [".", "", "/", "./", "./e.jpg", "dir/./f.jpg", "dir//g.jpg", "~/h.jpg",
             "%2e%2e/i.jpg", ".jpg", "...jpg", "a.jpg.", " .png", "CON.jpg", "a:b.jpg"]
DIR_PARTS = ["a", "sub", "dir with space", "été", "__MACOSX", ".hidden", "DCIM", "100MEDIA",
             "x" * 120, "ä" * 60]


@st.composite
def plain_names(draw: st.DrawFn) -> str:
    """A nested member name as cameras and zip tools write them."""
    parts = draw(st.lists(st.sampled_from(DIR_PARTS[:8]), max_size=3))
    ext = draw(st.sampled_from(IMAGE_EXTS))
    stem = draw(st.sampled_from(["img", "IMG_0001", "a", "0002_a", "x_2", "image", "DJI_"]))
    return "/".join([*parts, f"{stem}{draw(st.integers(0, 99))}.{ext}"])


@st.composite
def odd_names(draw: st.DrawFn) -> str | bytes:
    """Names a validator must survive: long, raw bytes, any text, odd dots and suffixes."""
    roll = draw(st.integers(0, 5))
    if roll == 0:  # past the 100 kept characters, past a file system's 255 bytes
        n = draw(st.sampled_from([101, 255, 256, 1000, 4000]))
        return draw(st.sampled_from(["a", "é", "_", "."])) * n + "." + draw(
            st.sampled_from(IMAGE_EXTS))
    if roll == 1:  # raw bytes, often not UTF-8
        raw = draw(st.binary(min_size=1, max_size=12)).replace(b"/", b"_")
        return raw + b"." + draw(st.sampled_from(IMAGE_EXTS)).encode()
    if roll == 2:
        return draw(st.text(min_size=1, max_size=30)) + "." + draw(st.sampled_from(IMAGE_EXTS))
    if roll == 3:
        return "/".join([*draw(st.lists(st.sampled_from(DIR_PARTS), max_size=4)),
                         f"f.{draw(st.sampled_from(IMAGE_EXTS + OTHER_EXTS))}"])
    return draw(st.sampled_from(ODD_NAMES))


def bomb_member(draw: st.DrawFn, size: int) -> Member:
    """An 'image' of zeros that deflates to a few kB."""
    magic = draw(st.sampled_from([b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n"]))
    return Member(f"bomb{draw(st.integers(0, 99))}.jpg", magic + bytes(size),
                  method=zipfile.ZIP_DEFLATED)


def _placeholder(raw: bytes, index: int) -> str:
    """An ASCII stand-in of the raw name's length, unlikely to occur anywhere else."""
    letters = hashlib.sha256(f"{index}:{raw!r}".encode()).hexdigest()
    return ("Q" + (letters * 4))[:len(raw)]


def build_zip(items: list[Member]) -> bytes:
    """The archive as ``zipfile`` writes it, then raw names and bit 11 patched in."""
    buf = io.BytesIO()
    patches: list[tuple[bytes, bytes, bool]] = []
    with zipfile.ZipFile(buf, "w") as zf:
        for i, m in enumerate(items):
            name = m.name
            if isinstance(name, bytes):
                name = name if len(name) >= 8 else name + b"_" * (8 - len(name))
                holder = _placeholder(name, i)
                patches.append((holder.encode(), name, m.utf8_flag))
                name = holder
            info = zipfile.ZipInfo(name, date_time=(2024, 1, 1, 0, 0, 0))
            info.compress_type = m.method
            mode = {"dir": stat.S_IFDIR | 0o755, "symlink": stat.S_IFLNK | 0o777,
                    "dir_attr": stat.S_IFDIR | 0o755}.get(m.kind, stat.S_IFREG | 0o644)
            # dir_attr: a directory's mode bits on a member that has data and no trailing /
            info.external_attr = mode << 16 | (0x10 if m.kind == "dir" else 0)
            zf.writestr(info, m.data)
    raw = bytearray(buf.getvalue())
    for holder, name, flag in patches:
        _patch_name(raw, holder, name, flag)
    return bytes(raw)


def _patch_name(raw: bytearray, holder: bytes, name: bytes, utf8_flag: bool) -> None:
    for sig, flag_at, name_at in ((b"PK\x03\x04", 6, 30), (b"PK\x01\x02", 8, 46)):
        pos = raw.find(sig)
        while pos != -1:
            if raw[pos + name_at:pos + name_at + len(holder)] == holder:
                raw[pos + name_at:pos + name_at + len(holder)] = name
                if utf8_flag:
                    flags = struct.unpack_from("<H", raw, pos + flag_at)[0] | 0x800
                    struct.pack_into("<H", raw, pos + flag_at, flags)
            pos = raw.find(sig, pos + 4)


def _each_cd_entry(raw: bytearray) -> list[int]:
    out, pos = [], raw.find(b"PK\x01\x02")
    while pos != -1:
        out.append(pos)
        pos = raw.find(b"PK\x01\x02", pos + 4)
    return out


ZIP_MUTATIONS = ["flip", "truncate", "forge_sizes", "forge_method", "encrypted", "prepend",
                 "append", "eocd_count", "eocd_cd_size"]


def mutate_zip(draw: st.DrawFn, data: bytes, how: str) -> bytes:
    """The archive broken in one way: headers, sizes, methods, flags, end record."""
    raw = bytearray(data)
    if how == "flip" and raw:
        for _ in range(draw(st.integers(1, 6))):
            raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(0, 255))
    elif how == "truncate":
        raw = raw[:draw(st.integers(0, max(len(raw) - 1, 0)))]
    elif how in ("forge_sizes", "forge_method", "encrypted"):
        value = draw(st.sampled_from([0, 1, 100, 2**31, 2**32 - 1]))
        method = draw(st.sampled_from([1, 6, 9, 12, 14, 93, 98, 99, 0xFFFF]))
        for pos in _each_cd_entry(raw):
            if how == "forge_sizes":
                struct.pack_into("<I", raw, pos + draw(st.sampled_from([20, 24])), value)
            elif how == "forge_method":
                struct.pack_into("<H", raw, pos + 10, method)
            else:
                flags = struct.unpack_from("<H", raw, pos + 8)[0] | 0x1
                struct.pack_into("<H", raw, pos + 8, flags)
    elif how == "prepend":
        raw = bytearray(draw(st.binary(min_size=1, max_size=64))) + raw
    elif how == "append":
        raw += draw(st.binary(min_size=1, max_size=64) | st.just(b"PK\x05\x06" + bytes(18)))
    elif how in ("eocd_count", "eocd_cd_size"):
        pos = raw.rfind(b"PK\x05\x06")
        if pos >= 0 and len(raw) - pos >= 22:
            if how == "eocd_count":
                n = draw(st.sampled_from([0, 1, 3, 0xFFFF, 60000]))
                struct.pack_into("<HH", raw, pos + 8, n, n)
            else:
                struct.pack_into("<I", raw, pos + 12, draw(st.sampled_from(
                    [0, 1, 0xFFFFFFFF, 10**9])))
    return bytes(raw)


NOT_ZIPS = [b"", b"PK", b"PK\x03\x04", b"PK\x05\x06" + bytes(18), b"\x1f\x8b\x08\x00",
            b"ustar" + bytes(512), b"%PDF-1.4\n", b"Rar!\x1a\x07\x00", b"7z\xbc\xaf\x27\x1c"]


@dataclass(frozen=True)
class UploadCase:
    """POST /jobs with this file part (and the options field, if any)."""

    zip_bytes: bytes
    filename: str = "scene.zip"
    options: str | None = None
    faults: tuple[str, ...] = ()  # what was done to the valid upload, for the report


UPLOAD_FAULTS = [
    "hostile_name", "odd_name", "odd_name", "directory", "dir_attr", "symlink", "duplicate",
    "broken_image", "broken_image", "broken_image", "non_image", "bomb", "small_bombs",
    "too_many_members", "few_images", "empty_zip", "method", "zip_mutation", "zip_mutation",
    "not_a_zip", "options", "filename",
]


@st.composite
def upload_cases(draw: st.DrawFn) -> UploadCase:
    """A zip of 3 to 6 good images, then faults."""
    items = [Member(draw(plain_names()), draw(good_image()))
             for _ in range(draw(st.integers(3, 6)))]
    how = draw(faults(UPLOAD_FAULTS))
    mutation = None
    filename, options = "scene.zip", None
    for fault in how:
        if fault == "hostile_name":
            items.append(Member(draw(st.sampled_from(HOSTILE_NAMES)), draw(good_image())))
        elif fault == "odd_name":
            name = draw(odd_names())
            items.append(Member(name, draw(good_image()),
                                utf8_flag=isinstance(name, bytes) and draw(st.booleans())))
        elif fault in ("directory", "dir_attr"):
            name = draw(plain_names() | odd_names())
            if fault == "directory" and isinstance(name, str):
                name = name.rstrip("/") + "/"
            items.append(Member(name, b"" if fault == "directory" else draw(good_image()),
                                kind=fault if fault == "dir_attr" else "dir"))
        elif fault == "symlink":
            items.append(Member(draw(plain_names()), b"/etc/passwd", kind="symlink"))
        elif fault == "duplicate" and items:
            dup = draw(st.sampled_from(items))
            name = dup.name if isinstance(dup.name, bytes) else draw(
                st.sampled_from([dup.name, dup.name.upper(), "other/" + dup.name]))
            items.append(Member(name, draw(good_image() | image_bytes())))
        elif fault == "broken_image":
            items.append(Member(draw(plain_names()), draw(image_bytes())))
        elif fault == "non_image":
            items.append(Member(draw(st.sampled_from(["notes.txt", "a.gif", "x", "thumbs.db",
                                                      "__MACOSX/._a.jpg", ".DS_Store"])),
                                draw(st.binary(max_size=64))))
        elif fault == "bomb":  # zeros, within the harness's few-MiB caps
            items.append(bomb_member(draw, draw(st.sampled_from([1 << 20, 3 << 20, 6 << 20]))))
        elif fault == "small_bombs":  # each under the per-member ratio floor
            items += [bomb_member(draw, (1 << 20) - 4096) for _ in range(draw(st.integers(2, 6)))]
        elif fault == "too_many_members":
            items += [Member(f"f{i}.txt", b"x") for i in range(draw(st.sampled_from([30, 41])))]
        elif fault == "few_images":
            items = items[:draw(st.integers(0, 2))]
        elif fault == "empty_zip":
            items = []
        elif fault == "method":
            method = draw(st.sampled_from([zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2,
                                           zipfile.ZIP_LZMA]))
            items = [Member(m.name, m.data, m.kind, method, m.utf8_flag) for m in items]
        elif fault == "zip_mutation":
            mutation = draw(st.sampled_from(ZIP_MUTATIONS))
        elif fault == "options":
            options = draw(options_text(max_options=3))
        elif fault == "filename":
            filename = draw(st.sampled_from(["scene.ZIP", "x.tar", "", "../../s.zip", "é.zip",
                                             "a" * 300, "s.zip\x00.jpg"]))
    items = draw(st.permutations(items))
    data = build_zip(items)
    if mutation is not None:
        data = mutate_zip(draw, data, mutation)
    if "not_a_zip" in how:
        data = draw(st.sampled_from(NOT_ZIPS) | image_bytes() | st.binary(max_size=256))
    return UploadCase(data, filename, options, tuple(how))


# --- the multipart form itself ----------------------------------------------------------------


@dataclass(frozen=True)
class FormCase:
    """POST /jobs with this raw body and Content-Type header."""

    body: bytes
    content_type: str
    faults: tuple[str, ...] = ()


FORM_FAULTS = ["content_type", "no_boundary", "quoted_boundary", "lf_only", "no_closing",
               "preamble", "epilogue", "extra_field", "file_twice", "options_twice",
               "no_file", "no_disposition", "odd_header", "field_case", "odd_filename",
               "empty_file", "part_content_type", "options_first"]


@st.composite
def form_cases(draw: st.DrawFn) -> FormCase:
    """A well-formed form (file, maybe options), then faults in its framing."""
    how = draw(faults(FORM_FAULTS))
    boundary = draw(st.sampled_from(["BB", "----WebKitFormBoundary7MA4YWxkTrZu0gW", "a" * 70,
                                     "x-y_z.1"]))
    eol = b"\n" if "lf_only" in how else b"\r\n"
    good = build_zip([Member(f"{i}.jpg", encoded_image(".jpg", 16, 16, 3, i)) for i in range(3)])
    file_name = "FILE" if "field_case" in how else "file"
    filename = draw(st.sampled_from(["", "../x.zip", "é.zip", "a\"b.zip", "x" * 500])) if (
        "odd_filename" in how) else "s.zip"
    parts: list[tuple[list[str], bytes]] = [
        ([f'Content-Disposition: form-data; name="{file_name}"; filename="{filename}"'],
         b"" if "empty_file" in how else good)]
    if draw(st.booleans()) or "options_twice" in how or "options_first" in how:
        parts.append((['Content-Disposition: form-data; name="options"'],
                      draw(options_text(max_options=2)).encode("utf-8", "surrogatepass")))
    if "options_first" in how:
        parts.reverse()
    if "options_twice" in how:
        parts.append((['Content-Disposition: form-data; name="options"'], b"{}"))
    if "file_twice" in how:
        parts.append((['Content-Disposition: form-data; name="file"; filename="b.zip"'], good))
    if "extra_field" in how:
        parts.append(([f'Content-Disposition: form-data; name="'
                       f'{draw(st.sampled_from(["other", "", "file ", "opt"]))}"'], b"x"))
    if "no_file" in how:
        parts = [p for p in parts if 'name="file"' not in p[0][0]] or [
            (['Content-Disposition: form-data; name="options"'], b"{}")]
    if "no_disposition" in how:
        parts[0] = ([], parts[0][1])
    if "part_content_type" in how:
        parts[0][0].append("Content-Type: " + draw(st.sampled_from(
            ["application/zip", "text/plain; charset=latin-1", "", "x" * 300])))
    if "odd_header" in how:
        parts[0][0].append(draw(st.sampled_from(["no colon here", ": empty name",
                                                 "X-" + "h" * 9000, "Content-Length: 1"])))
    delim = b"--" + boundary.encode()
    body = b"".join(delim + eol + eol.join(h.encode() for h in heads) + eol + eol + data + eol
                    for heads, data in parts)
    body += b"" if "no_closing" in how else delim + b"--" + eol
    if "preamble" in how:
        body = b"preamble text" + eol + body
    if "epilogue" in how:
        body += b"epilogue" + eol
    ctype = f"multipart/form-data; boundary={boundary}"
    if "quoted_boundary" in how:
        ctype = f'multipart/form-data; boundary="{boundary}"'
    if "no_boundary" in how:
        ctype = draw(st.sampled_from(["multipart/form-data", "multipart/form-data; boundary="]))
    if "content_type" in how:
        ctype = draw(st.sampled_from([
            "application/json", "multipart/mixed; boundary=BB", "", "text/plain",
            f"MULTIPART/FORM-DATA; boundary={boundary}",
            f"multipart/form-data; boundary={boundary}; charset=utf-8",
            f"multipart/form-data; boundary={boundary}x", "multipart/form-data; boundary=é"]))
    return FormCase(body, ctype, tuple(how))


# --- evaluation folders -----------------------------------------------------------------------

Part = str | bytes  # a path component; bytes: a raw name that need not be UTF-8


@dataclass(frozen=True)
class Entry:
    """One thing under the dataset folder."""

    parts: tuple[Part, ...]
    kind: Literal["dir", "file", "symlink"] = "file"
    data: bytes = b""
    target: str = ""  # of a symlink


@dataclass(frozen=True)
class EvaluationCase:
    """A dataset folder (``entries`` under a fresh folder of the datasets root) and the body of
    POST /evaluations; ``{case}`` / ``{abs}`` in the body's strings name that folder."""

    entries: tuple[Entry, ...]
    layout: str  # what the folder was built as
    body: Any  # JSON-able, or Raw for a body that is not JSON
    auth: str | None = "Bearer s3cret"
    faults: tuple[str, ...] = ()


# Around the 200 characters a scene id may have in SQL (a folder name may have 255 bytes).
LONG_SCENE_NAMES = ["x" * 196, "x" * 200, "y" * 201, "z" * 250, "é" * 127]
ODD_SCENE_NAMES = ["scene a", "été", ".hidden", "0001 ", "-1", "%2e%2e", "a:b", "ünïcode",
                   "0001\n"]


def _raw_part(draw: st.DrawFn, suffix: bytes = b"") -> bytes:
    return draw(st.binary(min_size=1, max_size=8)).replace(b"/", b"_").replace(b"\0", b"_") + suffix


def _good_truth(draw: st.DrawFn, scenes: list[str]) -> dict[str, Any]:
    return {"scenes": {s: {"tile_id": s, "target_latlon": [draw(st.floats(-90, 90)),
                                                          draw(st.floats(-180, 180))]}
                       for s in scenes}}


def _bad_truth(draw: st.DrawFn, scenes: list[str], how: str) -> bytes:
    """ground_truth.json broken as text, as a shape, or in one scene's values."""
    if how == "gt_text":
        return draw(st.sampled_from([b"", b"{", b'{"scenes": {"0001": ', b"\xff\xfe{}", b"\0",
                                     b"\xef\xbb\xbf{}", b'{"scenes": {"0001": NaN}}']))
    if how == "gt_shape":
        return to_json(draw(st.sampled_from([None, [], 42, "x", {"scenes": []}, {"scenes": 3},
                                             {"scenes": None}]) | any_json)).encode(
            "utf-8", "surrogatepass")
    coordinate = (st.floats(-400, 400, allow_nan=False) | st.sampled_from(RAW_NUMBERS)
                  | json_scalars)
    bad = st.fixed_dictionaries({}, optional={
        "target_latlon": st.lists(coordinate, max_size=3) | coordinate | st.just({"lat": 1}),
        "tile_id": st.sampled_from(["", "t" * 300, "../x"]) | json_scalars,
        "lat": coordinate, "lon": coordinate, "extra": any_json,
    }) | any_json
    truth = _good_truth(draw, scenes)
    victim = draw(st.sampled_from(scenes)) if scenes else "0001"
    truth["scenes"][victim] = draw(bad)
    if draw(st.booleans()):
        truth = truth["scenes"]  # the bare {scene: record} form
    return to_json(truth).encode("utf-8", "surrogatepass")


TILE_CSV = [b"tile_id,lat,lon,extent_m\n", b"tile_id,lat,lon\n0001,abc,1e999\n", b"\xff\xfe,,,\n",
            b"", b"a,b\n1,2,3,4,5\n", b"tile_id,lat,lon,extent_m\n0001,NaN,inf,-1\n"]
UNIVERSITY_FAULTS = [
    "no_query", "no_gallery", "query_is_file", "folder_case", "gt_text", "gt_shape",
    "gt_values", "gt_values", "gt_misplaced", "csv_malformed", "empty_scene", "non_image_files",
    "broken_images", "long_names", "raw_names", "odd_scene_name", "scene_subfolder",
    "symlinks", "extras", "no_scenes", "scene_is_file"]
SUES_FAULTS = [
    "no_drone", "no_satellite", "drone_is_file", "folder_case", "odd_heights", "height_is_file",
    "missing_height", "empty_scene", "non_image_files", "broken_images", "long_names",
    "raw_names", "odd_scene_name", "symlinks", "extras", "no_scenes"]
LONG_FILE_NAMES = ["a" * 240 + ".jpg", "b" * 250 + ".jpg", "é" * 120 + ".png",
                   "c" * 251 + ".jpeg"]


def _scene_faults(draw: st.DrawFn, how: list[str], folders: list[tuple[Part, ...]]) -> list[Entry]:
    """What the scene-level faults add to the scene folders (a layout's own are separate)."""
    out: list[Entry] = []
    for fault in how:
        if not folders:
            break
        folder = draw(st.sampled_from(folders))
        if fault == "non_image_files":
            out.append(Entry((*folder, draw(st.sampled_from(
                ["notes.txt", "x.gif", "thumbs.db", ".DS_Store", "a.tif", "b.JPG.txt"]))),
                data=draw(st.binary(max_size=32))))
        elif fault == "broken_images":
            for i in range(draw(st.integers(1, 3))):
                out.append(Entry((*folder, f"broken-{i}.{draw(st.sampled_from(IMAGE_EXTS))}"),
                                 data=draw(image_bytes())))
        elif fault == "long_names":
            out.append(Entry((*folder, draw(st.sampled_from(LONG_FILE_NAMES))),
                             data=draw(good_image())))
        elif fault == "raw_names":
            out.append(Entry((*folder, _raw_part(draw, b".jpg")), data=draw(good_image())))
        elif fault == "scene_subfolder":
            out.append(Entry((*folder, "sub", "image-99.jpeg"), data=draw(good_image())))
        elif fault == "symlinks":
            out.append(Entry((*folder, f"link-{draw(st.integers(0, 9))}.jpg"), "symlink",
                             target=draw(st.sampled_from(["/etc/hostname", "../../nowhere.jpg",
                                                          "/dev/null", ".", "/"]))))
    return out


def _scene_ids(draw: st.DrawFn, how: list[str]) -> list[Part]:
    ids: list[Part] = list(dict.fromkeys(draw(st.lists(
        st.sampled_from(["0001", "0002", "0839", "12", "1652"]), min_size=1, max_size=3))))
    if "odd_scene_name" in how:
        roll = draw(st.integers(0, 2))
        ids.append(draw(st.sampled_from(ODD_SCENE_NAMES)) if roll == 0 else _raw_part(draw)
                   if roll == 1 else draw(st.sampled_from(LONG_SCENE_NAMES)))
    return [] if "no_scenes" in how else ids


def _images(draw: st.DrawFn, folder: tuple[Part, ...], stem: str) -> list[Entry]:
    return [Entry((*folder, f"{stem}{i + 1:02d}.{draw(st.sampled_from(['jpeg', 'jpg', 'png']))}"),
                  data=draw(good_image())) for i in range(draw(st.integers(1, 3)))]


@st.composite
def university_tree(draw: st.DrawFn) -> tuple[list[Entry], list[str]]:
    how = draw(faults(UNIVERSITY_FAULTS))
    base: tuple[str, ...] = draw(st.sampled_from([(), ("test",)]))
    query = "QUERY_DRONE" if "folder_case" in how else "query_drone"
    ids = _scene_ids(draw, how)
    out: list[Entry] = []
    scene_dirs: list[tuple[Part, ...]] = []
    if "query_is_file" in how:
        out.append(Entry((*base, query), data=b"a file, not a folder"))
    elif "no_query" not in how:
        out.append(Entry((*base, query), "dir"))
        for i, s in enumerate(ids):
            if "scene_is_file" in how and i == 0:
                out.append(Entry((*base, query, s), data=b"a file"))
                continue
            out.append(Entry((*base, query, s), "dir"))
            if not ("empty_scene" in how and i == 0):
                out += _images(draw, (*base, query, s), "image-")
            scene_dirs.append((*base, query, s))
    if "no_gallery" not in how:
        out.append(Entry((*base, "gallery_satellite"), "dir"))
        for s in ids:
            name = s + (".jpg" if isinstance(s, str) else b".jpg")
            out.append(Entry((*base, "gallery_satellite", s, name), data=draw(good_image())))
    names = [s for s in ids if isinstance(s, str)]
    gt_fault = next((f for f in how if f.startswith("gt_") and f != "gt_misplaced"), None)
    if gt_fault is not None:
        truth: bytes | None = _bad_truth(draw, names, gt_fault)
    else:
        truth = to_json(_good_truth(draw, names)).encode() if draw(st.booleans()) else None
    if truth is not None:
        where = ("test", "query_drone") if "gt_misplaced" in how else base
        out.append(Entry((*where, "ground_truth.json"), data=truth))
    csv = draw(st.sampled_from(TILE_CSV)) if "csv_malformed" in how else TILE_CSV[0]
    out.append(Entry((*base, "gallery_satellite.csv"), data=csv))
    out += _scene_faults(draw, how, scene_dirs)
    if "extras" in how:
        out += draw(extras(base))
    return out, how


@st.composite
def sues_tree(draw: st.DrawFn) -> tuple[list[Entry], list[str]]:
    how = draw(faults(SUES_FAULTS))
    drone = "Drone-View" if "folder_case" in how else "drone-view"
    ids = _scene_ids(draw, how)
    out: list[Entry] = []
    scene_dirs: list[tuple[Part, ...]] = []
    if "drone_is_file" in how:
        out.append(Entry((drone,), data=b"not a folder"))
    elif "no_drone" not in how:
        out.append(Entry((drone,), "dir"))
        for i, s in enumerate(ids):
            heights = ["300"] + draw(st.lists(st.sampled_from(["150", "200", "250"]),
                                              max_size=2, unique=True))
            if "missing_height" in how:
                heights = heights[1:]
            if "odd_heights" in how:
                heights.append(draw(st.sampled_from(["123", "abc", "0300", "300 ", "-1"])))
            out.append(Entry((drone, s), "dir"))
            for h in heights:
                if "height_is_file" in how and h == "300":
                    out.append(Entry((drone, s, h), data=b"a height that is a file"))
                    continue
                out.append(Entry((drone, s, h), "dir"))
                if not ("empty_scene" in how and i == 0):
                    out += _images(draw, (drone, s, h), "")
                scene_dirs.append((drone, s, h))
    if "no_satellite" not in how:
        out.append(Entry(("satellite-view",), "dir"))
        for s in ids:
            out.append(Entry(("satellite-view", s, "0.png"), data=draw(good_image())))
    out += _scene_faults(draw, how, scene_dirs)
    if "extras" in how:
        out += draw(extras(()))
    return out, how


@st.composite
def extras(draw: st.DrawFn, base: tuple[str, ...]) -> list[Entry]:
    """Folders, files and links nobody asked for."""
    out = []
    for _ in range(draw(st.integers(1, 3))):
        name = draw(st.sampled_from(["README.md", "train", ".git", "query_satellite", "x.zip",
                                     "drone-view", "query_drone", "link", "gallery_drone"]))
        kind = draw(st.sampled_from(["dir", "file", "symlink"]))
        out.append(Entry((*base, name), kind, data=b"extra",
                         target=draw(st.sampled_from(["/etc", "..", "/nonexistent", name]))))
    return out


BODY_FAULTS = ["path", "path", "layout", "heights", "options", "extra_key", "not_json",
               "auth"]
ODD_PATHS = ["{case}/", "./{case}", "{case}/test", "{case}/drone-view", "{abs}", "../{case}",
             "{case}/../..", "/etc", ".", "", "/", "{case}\x00", "{case}\udc80", "\ud800",
             "{case}/link", "x" * 5000, "{case}/" + "a/" * 300, "~", "{case}/query_drone/..",
             "{case}/gallery_satellite.csv", "{case}\\..\\..", "//{case}", "no-such-folder"]


@st.composite
def evaluation_bodies(draw: st.DrawFn, layout: str) -> tuple[Any, str | None, list[str]]:
    """(body, Authorization header, faults): a valid request, then faults."""
    body: dict[str, Any] = {"dataset_path": "{case}", "layout": layout}
    if layout == "sues200" and draw(st.booleans()):
        body["heights"] = draw(st.sampled_from([[300], [150, 300], [300, 250, 200, 150]]))
    if draw(st.integers(0, 3)) == 0:
        body["options"] = {o.name: draw(valid_value(o))
                           for o in draw(st.lists(st.sampled_from(OPTIONS), max_size=3))}
    how = draw(st.integers(0, 2).flatmap(lambda n: st.just([]) if n else st.lists(
        st.sampled_from(BODY_FAULTS), min_size=1, max_size=2)))
    auth: str | None = "Bearer s3cret"
    for fault in how:
        if fault == "path":
            body["dataset_path"] = draw(st.sampled_from(ODD_PATHS) | st.text(max_size=20)
                                        | json_scalars)
        elif fault == "layout":
            body["layout"] = draw(st.sampled_from([
                "sues200" if layout == "university1652" else "university1652", "folder", "",
                "University1652", None]) | json_scalars)
        elif fault == "heights":
            body["heights"] = draw(st.lists(st.sampled_from(
                [150, 300, 0, -1, "300", 300.0, 300.5, 10**20, Raw("1e999"), None, True]),
                max_size=5) | json_scalars)
        elif fault == "options":
            body["options"] = draw(option_dicts(3) | json_scalars)
        elif fault == "extra_key":
            body[draw(st.sampled_from(["extra", "dataset", "Layout", "id"]))] = draw(json_scalars)
        elif fault == "auth":
            auth = draw(st.sampled_from([None, "Bearer wrong", "Basic s3cret", "Bearer ",
                                         "bearer s3cret", "Bearer s3cret "]))
    if "not_json" in how:
        return Raw(draw(st.sampled_from(["", "{", "[]", "null", '{"dataset_path": NaN}',
                                         "{" * 5000, to_json(body) + " x", "\ufeff{}"]))), auth, how
    return body, auth, how


@st.composite
def evaluation_cases(draw: st.DrawFn) -> EvaluationCase:
    layout = draw(st.sampled_from(["university1652", "sues200"]))
    tree, tree_faults = draw(university_tree() if layout == "university1652" else sues_tree())
    body, auth, body_faults = draw(evaluation_bodies(layout))
    return EvaluationCase(tuple(tree), layout, body, auth, (*tree_faults, *body_faults))


__all__ = [
    "Entry", "EvaluationCase", "FormCase", "Member", "OptionsCase", "Raw", "UploadCase",
    "build_zip", "encoded_image", "evaluation_cases", "form_cases", "good_image",
    "image_bytes", "option_dicts", "options_cases", "options_text", "to_json", "upload_cases",
    "valid_value",
]
