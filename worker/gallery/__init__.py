"""The geo-tagged satellite tile gallery: ingest of dataset layouts (``ingest``), vectors and
FAISS index on disk (``store``, ``files``, ``index``, ``live_index``), tile metadata behind a
repository (``tiles.TileRepository``; the service's is SQL), the tiles' local features
(``local_features``), map cutting (``map_tiles``) and the indexing stage (``indexing``).

Importing the package loads nothing; import from the submodule that defines a name.
"""
