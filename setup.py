"""Packaging beyond pyproject.toml: the top-level ``migrations/`` folder (the canonical source,
where ``alembic`` from the repo root finds it) ships inside the wheel as ``service.migrations``,
so a non-editable install can migrate its database (``service.db.migrations_dir``); and three
C++ extensions compiled by ``pip install``: the rasterizer's compositing kernels in AVX2 and
AVX-512, picked at run time (``worker/splat/_composite.cpp``), its projection and tile binning
(``worker/splat/_project.cpp``) and matching verification's one-pass nearest neighbours
(``worker/localize/_nearest.cpp``). All are optional: without a C++ compiler the install goes
on, the rasterizer uses its numba kernels (``worker.splat._cpu.compiled_unavailable()`` says
why) and matching numpy's passes, with the same results."""

from setuptools import Extension, find_packages, setup

# No -mavx2 for whole files: only the kernels are compiled for AVX2 / AVX-512 (pragmas in
# _composite.cpp, an AVX2 clone beside the baseline one in _project.cpp), so the modules still
# import on a CPU without them (and fall back, pick the baseline clone, or say so).
# No contraction into FMA behind the code's back: the forward and the backward compositing
# must take the same decisions, and _project.cpp's SIMD lanes compute what its scalar tail does.
FLAGS = ["-O3", "-std=c++17", "-fno-math-errno", "-ffp-contract=off", "-pthread"]
SHARED = {"include_dirs": ["worker"], "language": "c++", "optional": True,
          "depends": ["worker/_pybuffer.h", "worker/splat/_parallel.h",
                      "worker/splat/_binning.h"]}
composite = Extension("worker.splat._composite", sources=["worker/splat/_composite.cpp"],
                      extra_compile_args=FLAGS, extra_link_args=["-pthread"], **SHARED)
project = Extension("worker.splat._project", sources=["worker/splat/_project.cpp"],
                    extra_compile_args=FLAGS, extra_link_args=["-pthread"], **SHARED)
nearest = Extension("worker.localize._nearest", sources=["worker/localize/_nearest.cpp"],
                    extra_compile_args=FLAGS, **SHARED)

setup(
    packages=[*find_packages(include=["service*", "worker*"]),
              "service.migrations", "service.migrations.versions"],
    package_dir={"service.migrations": "migrations"},
    ext_modules=[composite, project, nearest],
)
