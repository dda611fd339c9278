"""One error family: every error the project raises on purpose is a GeolocError, and its class
alone decides the CLI's exit code and the API's HTTP status (worker.errors.CODES)."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from worker import errors
from worker.archive import ArchiveError, ArchiveStoreError, ArchiveTooLarge, NotAZip
from worker.datasets import DatasetError
from worker.features.base import ExtractorError
from worker.gallery.files import GalleryError
from worker.gallery.ingest import GalleryInputError
from worker.ground_plane import PlaneFitError
from worker.ingest import IngestError
from worker.options import OptionError
from worker.pipeline import PipelineError
from worker.sfm import SfMFailure
from worker.virtual_camera import VirtualCameraError

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("cls", "exit_code", "status"), [
    (ArchiveTooLarge, 1, 413), (NotAZip, 1, 415), (ArchiveError, 1, 422),
    (ArchiveStoreError, 74, 503), (DatasetError, 1, 422), (IngestError, 1, 422),
    (GalleryInputError, 1, 422), (OptionError, 1, 422), (GalleryError, 1, 409),
    (ExtractorError, 1, 422), (PipelineError, 1, 422), (SfMFailure, 1, 422),
    (PlaneFitError, 1, 422), (VirtualCameraError, 1, 422),
])
def test_each_error_maps_to_one_exit_code_and_status(cls: type, exit_code: int,
                                                     status: int) -> None:
    exc = cls("x")
    assert isinstance(exc, errors.GeolocError)
    assert errors.exit_code(exc) == exit_code and errors.http_status(exc) == status


def test_reconstruction_failures_share_the_fallback_class() -> None:
    """The pipeline falls back to the drone images alone on a ReconstructionError: SfM, the
    ground plane and the virtual camera all raise one (they used to escape as ValueErrors)."""
    from worker.ground_plane import fit_ground_plane

    flat = np.zeros((50, 3))
    with pytest.raises(errors.ReconstructionError):
        fit_ground_plane(flat, flat[:3] + [0, 0, 1])
    for cls in (SfMFailure, PlaneFitError, VirtualCameraError):
        assert issubclass(cls, errors.ReconstructionError)
    # Existing callers that catch ValueError still do.
    assert issubclass(PlaneFitError, ValueError) and issubclass(VirtualCameraError, ValueError)


def test_no_project_exception_outside_the_family() -> None:
    """Every exception class defined under worker/ and service/ derives from GeolocError,
    except ClaimLost (a BaseException on purpose: the runner's control flow, never shown) and
    the CLI's click exceptions."""
    import ast

    exempt = {"ClaimLost", "NotReady", "_BodyTooLarge"}
    outside = []
    for path in sorted(p for top in ("worker", "service") for p in (ROOT / top).rglob("*.py")):
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ClassDef) or node.name in exempt:
                continue
            if node.name.endswith(("Error", "Failure", "Exception")):
                cls = getattr(importlib.import_module(module), node.name)
                if not issubclass(cls, errors.GeolocError):
                    outside.append(f"{module}.{node.name}")
    assert not outside


def test_a_project_error_ends_localize_as_one_line(tmp_path: Path) -> None:
    """An indexed gallery whose extractor state was lost: loading its extractor fails inside
    ``geoloc localize`` (an ExtractorError, which used to escape as a traceback); the command
    ends with that sentence on one line and the table's exit code."""
    env = {"GEOLOC_DATA_DIR": str(tmp_path / "data"), "PATH": "/usr/bin:/bin"}
    geoloc = str(Path(sys.executable).parent / "geoloc")

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([geoloc, "--quiet", *args], env=env, capture_output=True,
                              text=True, timeout=300)

    town = tmp_path / "town"
    assert run("synth", str(town), "--scenes", "1", "--views", "3", "--size", "64",
               "--distractors", "1").returncode == 0
    assert run("index-gallery", str(town / "test")).returncode == 0
    (tmp_path / "data" / "gallery" / "extractor_state.npz").unlink()
    scene = next((town / "test" / "query_drone").iterdir())
    out = run("localize", str(scene))
    assert out.returncode == errors.exit_code(ExtractorError("x")), out.stderr
    assert "Traceback" not in out.stderr and "no vocabulary" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
