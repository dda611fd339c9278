"""The pipeline stages of the paper (§III), and the vocabulary every layer shares.

A stage takes paths, typed configs and, for retrieval, a gallery whose tile rows sit behind
``worker.gallery.tiles.TileRepository``; it never reads settings, the environment or SQL, and
imports nothing from ``service`` (``tests/test_layers.py`` checks it). The vocabulary modules
(``errors``, ``options``, ``result``, ``geo``, ``geojson``, ``archive``, ``images``,
``gallery.files``, ``metrics``) import no stage code, so the API may read them.
"""
