"""Iterative refinement of the virtual satellite camera (paper §III-A.4 and §III-B).

One module per piece of the method: ``initial_feature`` (Eq. 8), ``matching_verification``
(local features + RANSAC, N_m), ``candidate_camera`` (the camera that would see a tile),
``pose_verification`` (Δd, Δθ), ``consistency_fusion`` (Eq. 10–11), ``geofix`` (metric
location) and ``refinement`` (the loop that ties them together).
"""
