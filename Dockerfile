# Two images from one file, built from the repository root:
#   docker build --target runtime  -t soar:0.1.0 .           the service (deploy/statefulset.yaml)
#   docker build --target mapbuild -t soar-mapbuild:0.1.0 .  map builds (deploy/mapbuild-job.yaml)
# The runtime image is the light stack only (numpy, onnxruntime, gRPC, FastAPI): no torch,
# no open3d, no training checkpoints. Map building needs torch (CPU wheels) and open3d.
ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm

# ---- wheels of the two local packages; the sources and build tools stay in this stage ----
FROM ${PYTHON_IMAGE} AS wheels
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY clients/python /src/clients/python
COPY pyproject.toml README.md /src/
COPY model /src/model
COPY service /src/service
# The paper network (soar_paper) ships in the same distribution; its torch is behind an extra.
COPY research /src/research
RUN pip wheel --no-deps --wheel-dir /wheels ./clients/python .

# ---- the service ------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    SOAR_HOST=0.0.0.0 SOAR_LOG_FORMAT=json SOAR_CACHE_DIR=/var/cache/soar \
    NUMBA_CACHE_DIR=/var/cache/soar/numba
# tini as PID 1: it forwards SIGTERM to the service (which drains) and reaps zombies.
RUN apt-get update && apt-get install -y --no-install-recommends tini \
    && rm -rf /var/lib/apt/lists/*
# The paper network's demo checkpoint (torch) is for its tests only; serving reads ONNX only.
RUN --mount=type=bind,from=wheels,source=/wheels,target=/wheels \
    pip install /wheels/*.whl \
    && rm -f "$(python -c 'import soar, os; print(os.path.dirname(soar.__file__))')/assets/demo_checkpoint.pt"
# The decoded surface layers' cache (memory-mapped) and the compiled loops' (soar.jit: the
# packages are read-only to the service's user); Kubernetes mounts an emptyDir over it.
RUN useradd --uid 10001 --no-create-home --shell /usr/sbin/nologin soar \
    && install -d -o 10001 -g 10001 /var/cache/soar
USER 10001
EXPOSE 50051 8080
ENTRYPOINT ["tini", "--", "soar", "serve"]

# ---- map builds: the same packages with the training and data extras --------------------
FROM ${PYTHON_IMAGE} AS mapbuild
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HOME=/tmp MPLCONFIGDIR=/tmp/matplotlib
# libusb: open3d's wheels link it; so does libOpen3D link libEGL, libGL and libX11 (libgl1
# brings libx11-6), even for headless ray casting: without them `import open3d` fails.
# tini: as above.
RUN apt-get update && apt-get install -y --no-install-recommends tini libusb-1.0-0 libegl1 libgl1 \
    && rm -rf /var/lib/apt/lists/*
# torch from the CPU index: the default index would pull a multi-GB CUDA build.
RUN --mount=type=bind,from=wheels,source=/wheels,target=/wheels \
    pip install --extra-index-url https://download.pytorch.org/whl/cpu \
        /wheels/soar_client-*.whl "$(ls /wheels/soar-*.whl)[train,data]"
RUN useradd --uid 10001 --no-create-home --shell /usr/sbin/nologin soar
USER 10001
ENTRYPOINT ["tini", "--", "soar", "map", "build"]
