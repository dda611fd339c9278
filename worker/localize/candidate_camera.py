"""The candidate virtual camera that would see a verified tile (paper §III-B.1, step b/c).

Derivation. The current orthographic camera c maps a render pixel p to the ground plane
(scene frame) by a similarity with a reflection (image y points down):

    P_c(p) = C + (p_x - W/2) (s_w / W) x_c + (p_y - H/2) (s_h / H) y_c,

with C the footprint centre, x_c = (cos ψ, sin ψ) and y_c = (sin ψ, -cos ψ) the image axes on the
plane. Matching verification fits a 2-D similarity S (rotation φ, scale σ, shift b) taking render
pixels to tile pixels, both at W×H. A camera c' whose render *is* the tile must show at its pixel q
the ground point that the tile shows there, i.e. the point c renders at S⁻¹(q):

    P_c'(q) = P_c(S⁻¹ q).

P_c ∘ S⁻¹ is again a plane similarity with a reflection, so c' is a valid nadir camera with
  centre  C' = P_c(S⁻¹(W/2, H/2)),
  extent  s' = s / σ  (a tile covering more ground shows the scene smaller: σ < 1, s' > s),
  yaw     ψ' = direction on the plane of ∂P_c'/∂q_x = J_c S⁻¹ e_x.
Translation, yaw and extent are the only freedoms a nadir orthographic camera has, which is why a
similarity (not a homography) is the right model. Height is kept: it only orders depths.
"""

from __future__ import annotations

import numpy as np

from worker.virtual_camera import VirtualCamera


def camera_from_alignment(
    camera: VirtualCamera, similarity: np.ndarray | None, width: int, height: int
) -> VirtualCamera:
    """The camera whose W×H render would coincide with the tile, given S: render → tile pixels."""
    if similarity is None:
        raise ValueError("no alignment: matching verification found no similarity")
    S = np.asarray(similarity, dtype=np.float64)
    if S.shape != (2, 3):
        raise ValueError(f"similarity must be 2x3, got {S.shape}")
    A, b = S[:, :2], S[:, 2]
    sigma = float(np.sqrt(abs(np.linalg.det(A))))
    if not np.isfinite(sigma) or sigma < 1e-6:
        raise ValueError("degenerate similarity (zero scale)")
    A_inv = np.linalg.inv(A)
    centre_px = np.array([width / 2.0, height / 2.0])
    centre = camera.pixel_to_plane((A_inv @ (centre_px - b))[None], width, height)[0]
    # Plane direction of the candidate's image x axis: P_c is affine, so push a unit step through.
    step = camera.pixel_to_plane(
        (A_inv @ (centre_px + np.array([1.0, 0.0]) - b))[None], width, height
    )[0]
    d = step - centre
    yaw = float(np.arctan2(d[1], d[0]))
    return VirtualCamera(
        camera.frame,
        (float(centre[0]), float(centre[1])),
        yaw,
        camera.extent_w / sigma,
        camera.extent_h / sigma,
        camera.height,
    )
