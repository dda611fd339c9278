"""Packaging beyond pyproject.toml: the top-level ``migrations/`` folder (the canonical source,
where ``alembic`` from the repo root finds it) ships inside the wheel as ``service.migrations``,
so a non-editable install can migrate its database (``service.db.migrations_dir``)."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["service*", "worker*"]),
              "service.migrations", "service.migrations.versions"],
    package_dir={"service.migrations": "migrations"},
)
