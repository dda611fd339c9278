"""OpenCV's SIFT as SfM's features (``SfMConfig.sift == "opencv"``): found by OpenCV, matched
and mapped by COLMAP.

OpenCV's SIFT also starts on the image upsampled 2x, as COLMAP's does by default, and on these
CPUs extracts ~3x faster; its keypoints and descriptors are written into the COLMAP database as
COLMAP's own extraction would write them (bench/README.md "SfM" has what it does to the models).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from worker.errors import ReconstructionError
from worker.images import read_image

# OpenCV divides its contrast threshold by the layers per octave (3) before comparing it with the
# DoG response, VLFeat (COLMAP) compares its peak threshold directly.
OPENCV_CONTRAST_PER_PEAK = 3.0
COLMAP_DESCRIPTOR_SCALE = 512.0  # COLMAP's unit-norm float descriptor -> uint8

Features = dict[str, tuple[np.ndarray, np.ndarray]]  # image name -> (keypoints, descriptors)


def opencv_features(image_dir: Path, names: list[str], threads: int, max_size: int,
                    max_features: int, peak_threshold: float) -> Features:
    """:func:`opencv_sift` of every named image, an image per thread."""
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one image per thread beats OpenCV's own threads inside one image
    try:
        with ThreadPoolExecutor(max(1, threads)) as pool:
            found = pool.map(lambda n: opencv_sift(image_dir / n, max_size, max_features,
                                                   peak_threshold), names)
            return dict(zip(names, found, strict=True))
    finally:
        cv2.setNumThreads(previous)


def write_features(pycolmap: Any, db: Path, features: Features) -> None:
    """Replace the keypoints and descriptors of the database's images by ``features``."""
    database = pycolmap.Database.open(str(db))
    try:
        database.clear_keypoints()
        database.clear_descriptors()
        for image in database.read_all_images():
            kp, desc = features[image.name]
            database.write_keypoints(image.image_id, kp)
            database.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(
                pycolmap.FeatureExtractorType.SIFT, desc))
    finally:
        database.close()


def opencv_sift(path: Path, max_size: int, max_features: int,
                peak_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP keypoints [N, 4] (x, y, scale, orientation in radians; the centre of the top-left
    pixel at 0.5) and L1-root uint8 descriptors [N, 128] of one image, found by OpenCV's SIFT
    at COLMAP's peak threshold on the image downscaled to ``max_size`` when larger."""
    gray = read_image(path, cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise ReconstructionError(f"cannot read image {path.name} for SfM")
    scale = min(1.0, max_size / max(gray.shape))
    if scale < 1.0:
        size = (round(gray.shape[1] * scale), round(gray.shape[0] * scale))
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(nfeatures=max_features,
                           contrastThreshold=OPENCV_CONTRAST_PER_PEAK * peak_threshold)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or not kps:
        return np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8)
    kp = np.array([(k.pt[0], k.pt[1], k.size / 2, -np.deg2rad(k.angle)) for k in kps],
                  np.float32)
    kp[:, :3] /= scale
    kp[:, :2] += 0.5 / scale
    d = desc.astype(np.float32)
    d = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12))
    return kp, np.clip(np.round(COLMAP_DESCRIPTOR_SCALE * d), 0, 255).astype(np.uint8)
