"""Every option of a localization job, defined once (hloc-style).

``OPTIONS`` is the one table of the pipeline's settings; everything else derives from it:
``PipelineConfig``'s fields, defaults and validation (``worker.pipeline``), the ``geoloc
localize`` and ``geoloc evaluate`` flags (``service.commands._options``) and the API's
``JobOptions`` schema (``service.api.schemas``), all validating with the same ``Option.check``,
so a value is refused with the same sentence everywhere.

The defaults are the configuration measured on this project's own benchmark (``bench/modes.py``,
24 synthetic scenes, CPU-trained splats): they live in the ``default=`` of each row and nowhere
else. ``PRESETS["paper"]`` is the paper's §IV-B setting, kept for reproduction.

This module is a stage-level one: it imports nothing from ``service`` (nor torch, cv2, click or
pydantic), so the API, the CLI and the workers can all read it cheaply.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from worker.errors import InputError

Kind = Literal["int", "float", "floats", "choice", "str", "bool", "prior"]
Surface = Literal["api", "localize", "evaluate"]

#: Exposed by the job API (``JobOptions``), ``geoloc localize`` and ``geoloc evaluate``.
JOB: frozenset[str] = frozenset({"api", "localize", "evaluate"})

MODES = ("single", "mean", "render", "full")
FUSIONS = ("none", "self", "cross", "both")
RERANKS = ("none", "inliers")

#: Bounds of the ``prior`` option's members (inclusive, except ``radius_m`` > 0).
PRIOR_LAT = (-90.0, 90.0)
PRIOR_LON = (-180.0, 180.0)
PRIOR_MAX_RADIUS_M = 20_037_509.0  # half the Earth's circumference: anything beyond is everywhere


class OptionError(InputError):
    """A value an option refuses; the message is one sentence that names the option."""


@dataclass(frozen=True)
class Option:
    """One setting of a localization job."""

    name: str
    kind: Kind
    default: Any
    help: str
    min: float | None = None  # inclusive bounds of "int" / "float" options, and of each "floats"
    max: float | None = None
    max_items: int | None = None  # of a "floats" option (a non-empty list of numbers)
    choices: tuple[str, ...] = ()  # the values of a "choice" option
    max_length: int | None = None  # of a "str" option
    #: Values accepted besides the bounds, with what they mean: ``0`` (e.g. "no budget"), or
    #: ``"auto"`` (the stage's own default; the config stores it as ``None``).
    special: Mapping[Any, str] = field(default_factory=dict)
    surfaces: frozenset[str] = JOB
    #: Help about the ``None`` an option defaults to (e.g. "the gallery's", "off").
    none_means: str | None = None

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    @property
    def python_type(self) -> Any:
        base: Any = {
            "int": int, "float": float, "floats": tuple[float, ...], "choice": str, "str": str,
            "bool": bool, "prior": dict[str, float],
        }[self.kind]
        nullable = "auto" in self.special or self.default is None
        return base | None if nullable else base

    def bounds_text(self) -> str:
        """The accepted values, as the help and the error messages spell them."""
        if self.kind == "choice":
            return "one of " + ", ".join(self.choices)
        if self.kind == "prior":
            return "LAT,LON,RADIUS_M: latitude, longitude in degrees and a radius > 0 in metres"
        if self.kind == "str":
            return f"a name of at most {self.max_length} characters"
        if self.kind == "bool":
            return "true or false"
        if self.kind == "floats":
            return (f"1 to {self.max_items} numbers in {_num(self.min or 0)}..{_num(self.max or 0)}"
                    " (comma-separated on the command line)")
        parts = []
        if self.min is not None and self.max is not None:
            parts.append(f"{_num(self.min)}..{_num(self.max)}")
        elif self.min is not None:
            parts.append(f">= {_num(self.min)}")
        elif self.max is not None:
            parts.append(f"<= {_num(self.max)}")
        parts += [f"{v} ({meaning})" for v, meaning in self.special.items()]
        return " or ".join(parts)

    def _fail(self, value: Any) -> OptionError:
        return OptionError(f"{self.name} must be {self.bounds_text()}, got {value!r}")

    def check(self, value: Any) -> Any:
        """The value as the config stores it, or ``OptionError`` saying what is accepted."""
        if value is None and self.default is None:
            return None  # the option's "off" / "not set" (see none_means)
        if self.kind == "floats":
            return self._check_floats(value)
        if self.kind == "choice":
            if value not in self.choices:
                raise self._fail(value)
            return value
        if self.kind == "str":
            if value is None and self.default is None:
                return None
            if not isinstance(value, str) or not value or len(value) > (
                self.max_length or 1e9
            ) or not _is_text(value):
                raise self._fail(value)
            return value
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise self._fail(value)
            return value
        if self.kind == "prior":
            return check_prior(value, self.name)
        if isinstance(value, str | int | float) and not isinstance(value, bool) and (
            value in self.special
        ):
            return None if value == "auto" else (int if self.kind == "int" else float)(value)
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise self._fail(value)
            value = int(value)
        else:
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise self._fail(value)
            f = _float(value)
            if f is None or not math.isfinite(f):
                raise self._fail(value)
            value = f
        if (self.min is not None and value < self.min) or (
            self.max is not None and value > self.max
        ):
            raise self._fail(value)
        return value


    def _check_floats(self, value: Any) -> tuple[float, ...]:
        if isinstance(value, str | bytes | Mapping) or not isinstance(value, list | tuple):
            raise self._fail(value)
        item = replace(self, kind="float", special={})
        if not 1 <= len(value) <= (self.max_items or 1):
            raise self._fail(value)
        try:
            return tuple(item.check(v) for v in value)
        except OptionError:
            raise self._fail(value) from None


def _float(value: numbers.Real) -> float | None:
    """``float(value)``, or None for an integer past a float's range (JSON's ``1`` followed
    by 400 digits is a valid integer; ``float`` raises OverflowError on it)."""
    try:
        return float(value)
    except OverflowError:
        return None


def _is_text(value: str) -> bool:
    """No lone surrogate (JSON's ``"\\udc80"``): a name must be storable and printable."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else str(x)


def check_prior(value: Any, name: str = "prior") -> dict[str, float] | None:
    """``{"lat", "lon", "radius_m"}`` with finite numbers in range, or ``None`` (no prior)."""
    if value is None:
        return None
    keys = {"lat", "lon", "radius_m"}
    if not isinstance(value, Mapping) or set(value) != keys:
        raise OptionError(f"{name} must be an object with exactly lat, lon and radius_m, got "
                          f"{value!r}")
    out: dict[str, float] = {}
    for key, lo, hi in (("lat", *PRIOR_LAT), ("lon", *PRIOR_LON),
                        ("radius_m", 0.0, PRIOR_MAX_RADIUS_M)):
        v = value[key]
        f = None if isinstance(v, bool) or not isinstance(v, numbers.Real) else _float(v)
        if f is None or not math.isfinite(f):
            raise OptionError(f"{name}.{key} must be a finite number, got {v!r}")
        v = f
        if key == "radius_m" and not 0 < v <= hi:
            raise OptionError(f"{name}.radius_m must be > 0 and <= {_num(hi)} m, got {v!r}")
        if not lo <= v <= hi:
            raise OptionError(f"{name}.{key} must be in {_num(lo)}..{_num(hi)}, got {v!r}")
        out[key] = v
    return out


# The paper's §IV-B setting, for reproduction: a = 0.8, λ_m = 100 (Eq. 7, fixed in
# worker/virtual_camera.py), λ_s = 0.5, K = 10, N_m = 50, T = 2, 384 px renders, the final
# order by the fused cosine, and the splat trainer's own step count and Gaussian budget ("auto").
PAPER: dict[str, Any] = {
    "interpolation": 0.8,
    "lambda_s": 0.5,
    "top_k": 10,
    "fusion_k": 0,  # every survivor of the K verified
    "min_inliers": 50,
    "iterations": 2,
    "render_size": 384,
    "fusion": "both",
    "rerank": "none",
    "splat_iterations": "auto",
    "splat_max_gaussians": "auto",
    "splat_train_size": 0,
    "splat_stop_change": 0.0,
    # Not in the paper (ours, bench/modes.py --suite); these values are its behaviour.
    "initial": "single",
    "extent_factors": (1.0,),  # one extent: nothing to sweep (extent_stop)
    "margin": 0.0,
    "centre_window": 0,
    "drone_candidates": False,
    "render_candidates": False,
    "match_clahe": False,
    "ground_mosaic": False,
    "match_mutual": False,
    "match_ratio": 0.8,
    "match_tile_blur": 0.0,
    "orthophoto": False,
    "match_pool_views": False,
    "match_guided_k": 0,
    "match_frame_check": False,
    "fallback": "fused",
}

#: Named settings (hloc-style): a preset's values replace the defaults, explicit options win.
#: ``cpu`` is the defaults themselves (the measured configuration); ``paper`` reproduces §IV-B.
PRESETS: dict[str, dict[str, Any]] = {"cpu": {}, "paper": PAPER}
DEFAULT_PRESET = "cpu"


# The table. Defaults are the measured configuration, chosen on the dev seeds of the harder
# suite (`python bench/modes.py --suite --seed-set dev`; numbers in bench/README.md and the
# README's "Benchmark suite"): SfM has no metric scale and CPU splats are soft, so the tile is
# verified on T=0 renders at several extents, with a low N_m made safe by a margin over the
# alignments that put the scene elsewhere on the ground (worker/localize/ground_consensus.py);
# K = 100 plus the drone images' own top-K keep the true tile among the candidates when the
# global descriptor ranks it low; CLAHE before SIFT makes sun and season differences matchable.
OPTIONS: tuple[Option, ...] = (
    Option("preset", "choice", DEFAULT_PRESET, choices=tuple(PRESETS),
           help="Named settings: cpu, the measured defaults; paper, the paper's §IV-B values "
                "(reproduction). Options given explicitly win over the preset's."),
    Option("mode", "choice", "full", choices=MODES,
           help="Table III ablation: single drone image, mean of the drone features, the "
                "render at T=0, or the full iterative refinement."),
    Option("views", "int", 50, min=1, max=500, help="N_v: drone images used, sampled evenly."),
    Option("iterations", "int", 2, min=0, max=50, help="T: refinement iterations."),
    Option("top_k", "int", 100, min=1, max=1000, help="K: candidates verified per iteration."),
    Option("min_inliers", "int", 8, min=4, max=10_000,
           help="N_m: RANSAC inliers for a candidate to count as verified."),
    Option("fusion", "choice", "both", choices=FUSIONS,
           help="Consistency terms of the feature fusion (Eq. 11)."),
    Option("fusion_k", "int", 10, min=1, max=1000, special={0: "all"},
           help="Verified candidates (most inliers first) rendered and fused per iteration "
                "(Eq. 11)."),
    Option("interpolation", "float", 0.8, min=0.0, max=1.0,
           help="a of Eq. 9: how far the camera moves towards a verified candidate."),
    Option("lambda_s", "float", 0.5, min=0.0, max=1.0,
           help="λ_s of Eq. 11: weight of the previous feature in the fusion."),
    Option("rerank", "choice", "inliers", choices=RERANKS,
           help="Final order: fused cosine (the paper's), or tiles verified against the last "
                "render first, by inliers."),
    Option("render_size", "int", 384, min=64, max=2048,
           help="Side of the orthographic renders and of the tiles they are matched against, px."),
    Option("splat_iterations", "int", 400, min=1, max=30_000,
           special={"auto": "the trainer's measured default"}, help="3DGS training steps."),
    Option("splat_max_gaussians", "int", 0, min=1000, max=5_000_000,
           special={0: "no budget", "auto": "the trainer's per-pixel budget"},
           help="3DGS Gaussian budget."),
    Option("work_size", "int", 512, min=64, max=8192,
           help="Drone images are downscaled to this side for SfM and training, px."),
    # colmap: at its own size SfM on the real University-1652 buildings (512 px) was 4x faster
    # but their true-tile inliers fell 20-60 %; OpenCV's SIFT made SfM ~25 % faster there and
    # lost 4-20 % of them, all three lower (bench/README.md "SfM").
    Option("sfm_sift", "choice", "colmap", choices=("colmap", "colmap-native", "opencv"),
           help="SIFT of SfM: COLMAP's on the images upsampled 2x (its default), COLMAP's at "
                "the images' size (4x faster, fewer small features to seed the splats), or "
                "OpenCV's, also upsampled (~3x faster extraction); COLMAP matches and maps."),
    # auto: chosen on the real University-1652 buildings and the suite (bench/README.md "SfM").
    Option("sfm_pairs", "choice", "auto", choices=("auto", "exhaustive", "sequential", "overlap"),
           help="Image pairs SfM matches: all (exhaustive), each with its successors in name "
                "order (sequential), those a coarse match of each image's largest SIFT "
                "features predicts to overlap (any order), or auto (the predicted pairs up to 40 "
                "views, sequential above)."),
    # 256: on the real University-1652 buildings (512 px views) the same inliers as full-size
    # training at ~60 % of its time (bench/real_scenes.py; README "Real scenes").
    Option("splat_train_size", "int", 256, min=64, max=8192,
           special={0: "the working images' size"},
           help="3DGS trains on the working images downscaled to at most this side, px (the "
                "renders it must serve are top-down views of the whole scene)."),
    # 0.008: the suite's base, tall-oblique, sparse-small and hills (16 scenes) and the real
    # University-1652 buildings kept R@1 and their inliers with 0-25 % fewer steps (mean 16 %;
    # not run on the grid settings; bench/README.md, "Training early stop").
    Option("splat_stop_change", "float", 0.008, min=0.0, max=1.0,
           special={0.0: "train every step"},
           help="End 3DGS training early, once densification is over, when the top-down render "
                "changed by less than this mean absolute difference (0..1 per channel) over "
                "the last 25 steps."),
    Option("seed", "int", 0, min=0, max=2**31 - 1, help="Picks the drone image behind f_0."),
    Option("ranking_size", "int", 100, min=1, max=1000, help="Tiles kept in each ranking."),
    Option("extractor", "str", None, max_length=100, none_means="the gallery's",
           help="Global feature extractor; must be the one the gallery was indexed with."),
    Option("prior", "prior", None, none_means="the whole gallery",
           help="Approximate location: only tiles within RADIUS_M metres of LAT,LON."),
    # Ours, measured on bench/modes.py --suite; at these defaults the paper's behaviour.
    Option("initial", "choice", "mean", choices=("single", "mean"),
           help="f_0 of Eq. 8: one drone image's feature, or the mean of all of them."),
    Option("extent_factors", "floats", (0.7, 1.0, 1.5, 2.0, 3.0, 4.0), min=0.1, max=10.0,
           max_items=8,
           help="At T=0 candidates are also verified on renders of these multiples of Eq. "
                "7's footprint."),
    # 3: R@1 and inliers kept in a third of the time (bench/README.md "The extent sweep's stop")
    Option("extent_stop", "float", 3.0, min=1.0, max=100.0, special={0.0: "every extent"},
           help="At T=0, match the extents one at a time (Eq. 7's first) and stop once a tile "
                "verified with this many times the inliers of the best alignment elsewhere."),
    Option("margin", "float", 1.3, min=0.0, max=10.0,
           help="Verified also needs this many times the best other candidate's inliers."),
    Option("centre_window", "float", 0, min=0.05, max=5.0, special={0: "off"},
           help="For galleries cut around their targets (University-1652, SUES-200): verified "
                "also needs the scene centre within ± this fraction of the tile's middle."),
    Option("match_clahe", "bool", True,
           help="Equalise local contrast (CLAHE) of renders and tiles before matching."),
    Option("match_mutual", "bool", True,
           help="Keep only mutual nearest-neighbour matches in matching verification."),
    Option("match_ratio", "float", 0.95, min=0.5, max=1.0,
           help="Lowe's ratio test of matching verification (1: none, mutual matches only)."),
    Option("match_tile_blur", "float", 1.5, min=0.1, max=8.0, special={0: "off"},
           help="Blur tiles by this sigma (px at 384 px) before matching, to the sharpness of "
                "CPU-trained renders."),
    Option("ground_mosaic", "bool", True,
           help="Also verify on top-down views warped from the drone photos onto the ground "
                "plane (sharp where the splats are blurred)."),
    Option("match_pool_views", "bool", False,
           help="Verify a tile with one ground alignment fitted over the matches of every view "
                "(distinct tile keypoints counted), not the best single view."),
    Option("match_guided_k", "int", 10, min=2, max=50, special={0: "off"},
           help="Guided matching: after the first alignment, also accept a tile keypoint "
                "within the RANSAC radius of its predicted place among a render keypoint's "
                "this many nearest descriptors, and refit."),
    Option("match_frame_check", "bool", True,
           help="Count an inlier only if its keypoints' SIFT orientation and scale follow the "
                "alignment's rotation and scale."),
    Option("orthophoto", "bool", False,
           help="Draw the ground mosaic on the splats' surface (heights, occlusion) instead of "
                "the ground plane: a true orthophoto."),
    Option("drone_candidates", "bool", True,
           help="Also verify the drone images' own top-K tiles."),
    Option("render_candidates", "bool", True,
           help="Also verify the top-K tiles of the T=0 render's own feature (Eq. 8's e_0 "
                "mixes in the oblique drone images, which rank satellite tiles worse on a "
                "large gallery)."),
    Option("fallback", "choice", "rrf", choices=("fused", "rrf"),
           help="Order of the tiles nothing verified: fused cosine, or reciprocal-rank fusion "
                "with the drone images' mean."),
    Option("reuse", "bool", True, surfaces=frozenset({"localize"}),
           help="Keep a finished reconstruction and splats of the same input and settings."),
)

BY_NAME: dict[str, Option] = {o.name: o for o in OPTIONS}
DEFAULTS: dict[str, Any] = {o.name: o.check(o.default) for o in OPTIONS}


def on(surface: Surface) -> tuple[Option, ...]:
    """The options a surface exposes, in table order."""
    return tuple(o for o in OPTIONS if surface in o.surfaces)


def resolve(options: Mapping[str, Any] | None) -> dict[str, Any]:
    """Every option's value for a job: defaults, then the preset's, then the given ones.

    ``None`` means "not given" on every surface (a flag left out, a JSON field omitted or null)
    and never overrides a preset's value. Unknown names and bad values are an ``OptionError``.
    """
    given = {k: v for k, v in (options or {}).items() if v is not None}
    unknown = sorted(set(given) - set(BY_NAME))
    if unknown:
        raise OptionError(f"unknown option(s) {unknown}; known: {sorted(BY_NAME)}")
    preset = BY_NAME["preset"].check(given.get("preset", DEFAULT_PRESET))
    merged = {**{o.name: o.default for o in OPTIONS}, **PRESETS[preset], **given, "preset": preset}
    return {name: BY_NAME[name].check(value) for name, value in merged.items()}
