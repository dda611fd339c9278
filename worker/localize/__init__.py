"""Iterative refinement of the virtual satellite camera (paper §III-A.4 and §III-B).

One module per piece of the method: ``initial_feature`` (Eq. 8), ``matching_verification``
(local features + RANSAC, N_m), ``candidate_camera`` (the camera that would see a tile),
``pose_verification`` (Δd, Δθ), ``consistency_fusion`` (Eq. 10–11), ``geofix`` (metric
location) and ``refinement`` (the loop that ties them together).

The localize stage that ``worker.pipeline`` chains: ``run_config`` (``PipelineConfig``), ``run``
(the mode's plan, decided once, and what the steps share), ``adapters`` (the gallery and the
splats behind the loop's interfaces), ``reconstruction`` (SfM and splats, reused by stamp),
``steps`` (initial state, refinement, final ranking) and ``scene_fix`` (the geo-fix).
"""
