"""Packaging beyond pyproject.toml: the top-level ``migrations/`` folder (the canonical source,
where ``alembic`` from the repo root finds it) ships inside the wheel as ``service.migrations``,
so a non-editable install can migrate its database (``service.db.migrations_dir``); and the
rasterizer's AVX2 compositing kernels (``worker/splat/_composite.cpp``), compiled by ``pip
install``. They are optional: without a C++ compiler the install goes on and the rasterizer uses
its numba kernels (``worker.splat._cpu.compiled_unavailable()`` says why)."""

from setuptools import Extension, find_packages, setup

composite = Extension(
    "worker.splat._composite",
    sources=["worker/splat/_composite.cpp"],
    # No -mavx2 for the whole file: only the kernels are compiled for AVX2 (a pragma), so the
    # module still imports on a CPU without it and reports available() False.
    extra_compile_args=["-O3", "-std=c++17", "-fno-math-errno", "-pthread"],
    extra_link_args=["-pthread"],
    language="c++",
    optional=True,
)

setup(
    packages=[*find_packages(include=["service*", "worker*"]),
              "service.migrations", "service.migrations.versions"],
    package_dir={"service.migrations": "migrations"},
    ext_modules=[composite],
)
