# hybrid-impulse: the HTTP service on a slim Python base, CPU-only torch, as a non-root user.
#
#   docker build -f docker/Dockerfile -t hybrid-impulse .                 # wheels from docker/wheels/
#   docker build -f docker/Dockerfile --build-arg TORCH_WHEELS=path/in/context -t hybrid-impulse .
#   docker run -p 127.0.0.1:8000:8000 -v hybrid-impulse-data:/data hybrid-impulse
#
# torch is pinned to 2.13.0 and installed only from the wheel directory TORCH_WHEELS (inside the
# build context; see docker/wheels/README.md), never resolved from an index: an index would hand
# Linux the multi-GB CUDA build. The build fails if the CPU wheel is not there.

ARG PYTHON_VERSION=3.11

FROM python:${PYTHON_VERSION}-slim AS build
ARG TORCH_WHEELS=docker/wheels
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
COPY ${TORCH_WHEELS}/ /wheels/
# torch first, from the local wheels only (its own small dependencies come with the project
# below); then the project, whose torch==2.13.0 the CPU build (2.13.0+cpu) already satisfies.
RUN pip install --no-index --no-deps --find-links /wheels "torch==2.13.0"
WORKDIR /src
COPY pyproject.toml README.md ./
COPY engine engine
COPY learner learner
COPY service service
# The `hybrid-impulse` script is cli.main: without it the image cannot start.
COPY cli cli
# With the cluster extra (Ray, psycopg): one image for a single process, a head and its workers.
RUN pip install --find-links /wheels ".[cluster]" && pip check

FROM python:${PYTHON_VERSION}-slim
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    # Inside the container the service listens on all interfaces; compose publishes it on the
    # host's loopback only.
    HYBRID_IMPULSE_HOST=0.0.0.0 \
    HYBRID_IMPULSE_PORT=8000 \
    HYBRID_IMPULSE_DATA_DIR=/data \
    # numba's compiled kernels, cached at build time so a container starts in seconds.
    NUMBA_CACHE_DIR=/opt/numba-cache \
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
RUN useradd --system --uid 10001 --home-dir /home/app --create-home app \
    && mkdir -p /data /opt/numba-cache && chown app:app /data
COPY --from=build /opt/venv /opt/venv
# Compile (and cache) the engine's kernels once, then let the service user add to the cache.
RUN python -c "from engine import World, load_scene; World(load_scene('pyramid_4')).step(3); World(load_scene('pendulum')).step(3)" \
    && chown -R app:app /opt/numba-cache
USER app
WORKDIR /home/app
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('HYBRID_IMPULSE_PORT', '8000'), timeout=4)"
STOPSIGNAL SIGTERM
CMD ["hybrid-impulse", "serve"]
