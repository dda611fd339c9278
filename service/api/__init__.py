"""The HTTP API (FastAPI). Build it with :func:`service.api.main.create_app`."""
