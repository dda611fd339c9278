"""The service around the pipeline, in three layers that import downwards only:

* shared ground: ``config`` (settings), ``db`` (sessions, migrations), ``models``, ``crud``;
* ``jobs``: the Celery app, its tasks and the runner that wires ``worker`` stages to the
  database;
* on top, the API (``api``, ``uploads``: sends tasks by name, never imports stage code) and the
  ``geoloc`` CLI (``cli``, ``commands``).

``tests/test_layers.py`` fails when a module reaches up.
"""
