# The geoloc image: API (`geoloc serve`, the default command) and workers (`geoloc worker`).
#
#   docker build -t geoloc .                                   # CPU torch (default)
#   docker build --build-arg TORCH_VARIANT=cu128 -t geoloc:cu128 .   # CUDA 12.8 torch build
#   docker build --build-arg TORCH_INDEX=https://mirror.example/whl/cu128 ...  # own mirror
#
# Pinned base: an exact patch release of the slim Debian 12 image (add "@sha256:<digest>" from
# your registry to pin it byte for byte).
ARG PYTHON_IMAGE=python:3.11.14-slim-bookworm
FROM ${PYTHON_IMAGE}

# Which torch build: "cpu" (default) or a CUDA variant of the PyTorch index (cu126, cu128 ...).
ARG TORCH_VARIANT=cpu
ARG TORCH_INDEX=https://download.pytorch.org/whl/${TORCH_VARIANT}

ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1 \
    GEOLOC_DATA_DIR=/data GEOLOC_DATASETS_DIR=/datasets
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 geoloc \
    && useradd --system --uid 10001 --gid geoloc --home-dir /app --shell /usr/sbin/nologin geoloc
WORKDIR /app
# torch first, from its own index and pinned (the same version pyproject.toml pins; a CUDA
# build's local label, e.g. 2.13.0+cu128, satisfies it).
RUN pip install "torch==2.13.0" --index-url "${TORCH_INDEX}"
COPY pyproject.toml setup.py README.md alembic.ini ./
COPY service ./service
COPY worker ./worker
COPY migrations ./migrations
# A regular (non-editable) install: the migrations ship inside it as service.migrations. g++ only
# for this step: it compiles the rasterizer's AVX2 compositing kernels (without it pip goes on
# and the numba kernels run, slower); removed in the same layer.
RUN apt-get update && apt-get install -y --no-install-recommends g++ \
    && pip install . && rm -rf build *.egg-info \
    && python -c "from worker.splat import _cpu; print('compiled compositing:', _cpu.compiled_unavailable() or 'built')" \
    && apt-get purge -y g++ && apt-get autoremove -y && rm -rf /var/lib/apt/lists/*
# numba's compiled kernels on the data volume: the installed package is root-owned and the
# user has no writable home (worker/numba_cache.py), and a recreated container keeps them
# (a first training compiles them for ~15 s).
ENV NUMBA_CACHE_DIR=/data/numba-cache
RUN mkdir -p /data/numba-cache /datasets /weights && chown -R geoloc:geoloc /data
USER geoloc
VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status != 200)"]
CMD ["geoloc", "serve", "--host", "0.0.0.0", "--port", "8000"]
