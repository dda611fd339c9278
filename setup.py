"""Packaging beyond pyproject.toml: the top-level ``migrations/`` folder (the canonical source,
where ``alembic`` from the repo root finds it) ships inside the wheel as ``service.migrations``,
so a non-editable install can migrate its database (``service.db.migrations_dir``); and two
C++ extensions compiled by ``pip install``: the rasterizer's AVX2 compositing kernels
(``worker/splat/_composite.cpp``) and matching verification's one-pass nearest neighbours
(``worker/localize/_nearest.cpp``). Both are optional: without a C++ compiler the install goes
on, the rasterizer uses its numba kernels (``worker.splat._cpu.compiled_unavailable()`` says
why) and matching numpy's passes, with the same results."""

from setuptools import Extension, find_packages, setup

# No -mavx2 for whole files: only the kernels are compiled for AVX2 (a pragma), so the modules
# still import on a CPU without it (and fall back or say so).
FLAGS = ["-O3", "-std=c++17", "-fno-math-errno", "-pthread"]
SHARED = {"include_dirs": ["worker"], "depends": ["worker/_pybuffer.h"], "language": "c++",
          "optional": True}
composite = Extension("worker.splat._composite", sources=["worker/splat/_composite.cpp"],
                      extra_compile_args=FLAGS, extra_link_args=["-pthread"], **SHARED)
nearest = Extension("worker.localize._nearest", sources=["worker/localize/_nearest.cpp"],
                    extra_compile_args=FLAGS, **SHARED)

setup(
    packages=[*find_packages(include=["service*", "worker*"]),
              "service.migrations", "service.migrations.versions"],
    package_dir={"service.migrations": "migrations"},
    ext_modules=[composite, nearest],
)
