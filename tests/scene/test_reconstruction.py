"""End to end on a synthetic orbit: ingest -> SfM -> ground plane -> virtual camera -> record."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from worker.ingest import IngestConfig
from worker.scene import SceneRecord, reconstruct_scene
from worker.sfm import SfMConfig, SfMFailure, run_sfm
from worker.sfm_model import align_similarity
from worker.synth import SynthConfig, make_dataset

MAX_EMPTY_FRACTION = 0.25  # of the Eq. 7 grid cells inside the chosen footprint
MAX_PLANE_ERROR_DEG = 3.0


@pytest.fixture(scope="module")
def synth_scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("synth")
    make_dataset(out, SynthConfig(seed=0, views=20, size=256, distractors=0))
    gt = json.loads((out / "test/ground_truth.json").read_text())
    sid, scene = next(iter(gt["scenes"].items()))
    return out / "test/query_drone" / sid, scene


@pytest.fixture(scope="module")
def record(synth_scene, tmp_path_factory: pytest.TempPathFactory) -> SceneRecord:
    return reconstruct_scene(synth_scene[0], tmp_path_factory.mktemp("job"))


def _gt_alignment(rec: SceneRecord, scene: dict) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ground-truth world -> SfM world, from the camera centres (Umeyama)."""
    by_name = {f"{k:04d}_{Path(v['image']).stem}.png": v for k, v in enumerate(scene["views"])}
    c_sfm, c_gt = [], []
    for v in rec.views:
        T = np.array(by_name[v.name]["viewmat"])
        c_gt.append(-T[:3, :3].T @ T[:3, 3])
        c_sfm.append(v.center)
    return align_similarity(np.array(c_gt), np.array(c_sfm))


def _first_views(folder: Path, dest: Path, n: int = 8) -> Path:
    """A folder with the first ``n`` views of the orbit (a quick SfM)."""
    dest.mkdir()
    for p in sorted(folder.iterdir())[:n]:
        shutil.copy(p, dest / p.name)
    return dest


@pytest.mark.slow
def test_sfm_registers_and_plane_matches_truth(record: SceneRecord, synth_scene) -> None:
    _, scene = synth_scene
    assert record.sfm["registered"] >= 0.9 * record.sfm["total"]
    assert record.sfm["num_points"] > 300
    assert record.sfm["mean_reproj_error_px"] < 1.5
    s, R, t = _gt_alignment(record, scene)
    up_sfm = R @ np.array(scene["up"])
    err = np.degrees(np.arccos(np.clip(record.plane.normal @ up_sfm, -1, 1)))
    assert err < MAX_PLANE_ERROR_DEG
    # The exported K is PINHOLE and close to the true one; views carry what the trainer needs.
    K_true = np.array(scene["camera"]["K"])
    v = record.views[0]
    assert v.width == 256 and v.height == 256 and v.path.is_file()
    assert abs(v.K[0, 0] / K_true[0, 0] - 1) < 0.05
    np.testing.assert_allclose(v.viewmat[3], [0, 0, 0, 1])


@pytest.mark.slow
def test_virtual_camera_covers_target(record: SceneRecord, synth_scene) -> None:
    _, scene = synth_scene
    s, R, t = _gt_alignment(record, scene)
    target = s * R @ np.array([*scene["target_xy"], 0.0]) + t
    cam = record.camera
    assert cam.contains(cam.world_to_plane(target[None])[:, :2])[0]
    assert record.camera_fit["empty_fraction"] <= MAX_EMPTY_FRACTION
    # The footprint is drone-footprint sized: between 100 m and 400 m in true metres.
    assert 100 < cam.extent_w / s < 400
    V = cam.to_viewmat()
    assert np.all(record.xyz @ V[:3, :3].T[:, 2] + V[2, 3] > 0)


@pytest.mark.slow
def test_record_roundtrip(record: SceneRecord) -> None:
    back = SceneRecord.load(record.job_dir)
    np.testing.assert_array_equal(back.xyz, record.xyz)
    np.testing.assert_allclose(back.camera.to_viewmat(), record.camera.to_viewmat())
    np.testing.assert_allclose(back.plane.normal, record.plane.normal)
    assert [v.name for v in back.views] == [v.name for v in record.views]
    np.testing.assert_allclose(back.views[3].viewmat, record.views[3].viewmat)
    assert (record.model_dir / "points3D.bin").is_file()
    # Slots for the trainer / T=0 render are empty until someone writes them.
    assert back.splats_path is None and back.render_t0_path is None
    manifest = json.loads((record.job_dir / "scene/scene.json").read_text())
    assert manifest["splats"] is None and manifest["render_t0"] is None


def test_two_images_take_the_fallback_path(synth_scene, tmp_path: Path) -> None:
    folder, _ = synth_scene
    with pytest.raises(SfMFailure) as e:
        reconstruct_scene(folder, tmp_path / "job", IngestConfig(n_views=2))
    assert "needs >= 3" in e.value.reason and e.value.stats["total"] == 2


@pytest.mark.slow
def test_unrelated_images_fail_with_a_reason(tmp_path: Path) -> None:
    import cv2

    d = tmp_path / "noise"
    d.mkdir()
    for k in range(4):  # texture-rich but unrelated: matching yields nothing consistent
        rng = np.random.default_rng(k)
        img = cv2.resize(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8), (128, 128))
        cv2.imwrite(str(d / f"{k}.png"), img)
    with pytest.raises(SfMFailure) as e:
        run_sfm(d, tmp_path / "sfm", SfMConfig())
    assert e.value.reason


def test_no_mapping_hook_where_sfm_fails_before_mapping(tmp_path: Path) -> None:
    import cv2

    d = tmp_path / "two"
    d.mkdir()
    for k in range(2):
        cv2.imwrite(str(d / f"{k}.png"), np.full((64, 64, 3), 40 * k, np.uint8))
    calls: list[int] = []
    with pytest.raises(SfMFailure, match="needs >= 3"):
        run_sfm(d, tmp_path / "sfm", SfMConfig(), on_mapping=lambda: calls.append(1))
    assert calls == []


@pytest.mark.slow
def test_guided_matching_is_retried_only_when_a_view_is_left_out(synth_scene,
                                                                  tmp_path: Path) -> None:
    import cv2

    d = _first_views(synth_scene[0], tmp_path / "views")
    complete = run_sfm(d, tmp_path / "a", SfMConfig())
    assert complete.registered == 8 and complete.matcher == "overlap"  # auto, <= 40 views
    # An image of nothing in the scene stays unregistered: matched again with guidance.
    rng = np.random.default_rng(0)
    cv2.imwrite(str(d / "zz_noise.png"),
                cv2.resize(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8), (256, 256)))
    seen: list[tuple[int, list[Path]]] = []

    def at_mapping() -> None:  # what the hook sees: matches in the database, no model yet
        import pycolmap

        db = pycolmap.Database.open(tmp_path / "b" / "database.db")
        seen.append((db.num_matches(), sorted((tmp_path / "b" / "sparse").iterdir())))
        db.close()

    retried = run_sfm(d, tmp_path / "b", SfMConfig(), on_mapping=at_mapping)
    # After predicted pairs the retry matches all of them, guided.
    assert retried.matcher == "exhaustive guided" and retried.registered == 8
    assert len(seen) == 1 and seen[0][0] > 0 and seen[0][1] == []  # once, before the first map
    never = run_sfm(d, tmp_path / "c", SfMConfig(guided_matching="never"))
    assert never.matcher == "overlap" and never.registered == 8
    exhaustive = run_sfm(d, tmp_path / "d", SfMConfig(matcher="exhaustive"))
    assert exhaustive.matcher == "exhaustive guided" and exhaustive.registered == 8


@pytest.mark.slow
def test_names_with_spaces_match_every_pair(synth_scene, tmp_path: Path) -> None:
    # COLMAP reads a pair list split at spaces: such names cannot be listed.
    d = _first_views(synth_scene[0], tmp_path / "views")
    for p in sorted(d.iterdir()):
        p.rename(d / f"view {p.name}")
    (tmp_path / "a").mkdir()
    (tmp_path / "a/pairs.txt").write_text("old.png other.png\n")  # an earlier run's
    res = run_sfm(d, tmp_path / "a", SfMConfig(matcher="overlap"))
    assert res.matcher == "exhaustive" and res.registered == 8
    assert not (tmp_path / "a/pairs.txt").exists()  # no stale list beside this run's model


def test_missing_record_is_explained(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="scene.json"):
        SceneRecord.load(tmp_path)
    shutil.rmtree(tmp_path)


@pytest.mark.slow
def test_sift_upsampling_reaches_colmap(synth_scene, tmp_path: Path) -> None:
    import sqlite3

    d = _first_views(synth_scene[0], tmp_path / "views")

    def keypoints(work: Path) -> int:
        with sqlite3.connect(work / "database.db") as db:
            return int(db.execute("SELECT SUM(rows) FROM keypoints").fetchone()[0])

    up = run_sfm(d, tmp_path / "up", SfMConfig())
    flat = run_sfm(d, tmp_path / "flat", SfMConfig(sift="colmap-native"))
    assert up.summary()["sift_first_octave"] == -1 and flat.summary()["sift_first_octave"] == 0
    # The upsampled octave finds the small-scale features: several times as many.
    assert keypoints(tmp_path / "up") > 2 * keypoints(tmp_path / "flat")


def test_opencv_keypoints_follow_colmap_conventions(tmp_path: Path) -> None:
    import cv2

    from worker.sfm_opencv import opencv_sift

    img = np.full((96, 128), 40, np.uint8)
    cv2.circle(img, (70, 30), 6, 230, -1)  # one bright blob, centred on pixel (70, 30)
    cv2.imwrite(str(tmp_path / "blob.png"), img)
    cfg = SfMConfig()
    kp, desc = opencv_sift(tmp_path / "blob.png", cfg.max_image_size, cfg.max_num_features,
                           cfg.sift_peak_threshold)
    assert kp.shape[1] == 4 and desc.shape == (len(kp), 128) and desc.dtype == np.uint8
    # COLMAP puts the centre of the top-left pixel at (0.5, 0.5): the blob at (70.5, 30.5).
    nearest = kp[np.argmin(np.hypot(kp[:, 0] - 70.5, kp[:, 1] - 30.5))]
    assert np.hypot(nearest[0] - 70.5, nearest[1] - 30.5) < 0.5
    # L1-root normalised and scaled by 512, as COLMAP stores its own: unit L2 norm after /512.
    norms = np.linalg.norm(desc.astype(np.float64) / 512.0, axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=0.05)
    # Larger than max_image_size: found on the downscaled image, reported at full size.
    big = cv2.resize(img, (256, 192), interpolation=cv2.INTER_LINEAR)
    cv2.imwrite(str(tmp_path / "big.png"), big)
    kp2, _ = opencv_sift(tmp_path / "big.png", 128, cfg.max_num_features, cfg.sift_peak_threshold)
    near2 = kp2[np.argmin(np.hypot(kp2[:, 0] - 141.0, kp2[:, 1] - 61.0))]
    assert np.hypot(near2[0] - 141.0, near2[1] - 61.0) < 1.5


@pytest.mark.slow
def test_opencv_features_reconstruct_the_orbit(synth_scene, tmp_path: Path) -> None:
    d = _first_views(synth_scene[0], tmp_path / "views")
    res = run_sfm(d, tmp_path / "cv", SfMConfig(sift="opencv"))
    assert res.registered == 8 and res.num_points > 300
    assert res.mean_reproj_error < 1.0
    cam = next(iter(res.reconstruction.cameras.values()))
    assert (cam.width, cam.height) == (256, 256)  # the thumbnail extraction kept the full size


@pytest.mark.slow
def test_overlap_pairs_reconstruct_the_orbit_from_fewer_matches(synth_scene,
                                                                tmp_path: Path) -> None:
    folder, _ = synth_scene
    n = len(list(folder.iterdir()))
    res = run_sfm(folder, tmp_path / "ov", SfMConfig(matcher="overlap", overlap_neighbors=4))
    assert res.matcher == "overlap" and res.registered == n and res.num_points > 300
    assert res.mean_reproj_error < 1.5
    pairs = [line.split() for line in (tmp_path / "ov/pairs.txt").read_text().splitlines()]
    assert n - 1 <= len(pairs) < n * (n - 1) // 2 // 2  # under half of the exhaustive pairs
    # Along the orbit, a view's predicted partners are its neighbours: most pairs lie a few
    # views apart (the names carry the orbit index).
    index = [(int(re.search(r"\d+", a)[0]), int(re.search(r"\d+", b)[0])) for a, b in pairs]
    gaps = [min(abs(i - j), n - abs(i - j)) for i, j in index]
    assert np.median(gaps) <= 3
