# syntax=docker/dockerfile:1
# vadv2-serve images. Build from the repository root:
#   docker build -f docker/Dockerfile --target runtime -t vadv2-serve .
#   docker build -f docker/Dockerfile --target trainer -t vadv2-train .
#   docker build -f docker/Dockerfile --target ray -t vadv2-serve-ray .    # KubeRay (k8s/rayservice.yaml)
# BASE_IMAGE (runtime, trainer) and RAY_IMAGE (ray) name other base images, e.g. one made locally
# where no registry can be reached: docker/test-image.sh builds all three that way and runs them.
ARG BASE_IMAGE=python:3.11-slim
ARG RAY_IMAGE=rayproject/ray:2.61.0-py311-cpu

# ---- runtime: the service, no torch -------------------------------------------------------
FROM ${BASE_IMAGE} AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    VADV2_HOST=0.0.0.0 VADV2_PORT=8000 VADV2_GRPC_PORT=8001
WORKDIR /app
COPY pyproject.toml README.md ./
COPY models ./models
COPY exporter ./exporter
COPY service ./service
# The root distribution's runtime dependencies only (fastapi, uvicorn, pydantic, onnxruntime,
# numpy, prometheus-client, pillow); the served export comes in as package data, the only data the
# wheel carries (the import rules keep torch out: docs/development.md, "Layout and layering").
# pip builds in the tree: drop its build/ copy of the package (and the model files) in the same layer.
RUN pip install . && rm -rf build *.egg-info && useradd --system --uid 10001 --home /app vadv2
USER vadv2
# Mount another model directory here and set VADV2_MODEL_DIR=/models/<name>/<version>.
VOLUME ["/models"]
EXPOSE 8000 8001
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ.get(\"VADV2_PORT\", \"8000\")}/readyz', timeout=2)"
ENTRYPOINT ["vadv2-serve"]

# ---- trainer: data generation, training and export, with torch (CPU wheel) ----------------
FROM ${BASE_IMAGE} AS trainer
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 SDL_VIDEODRIVER=offscreen
WORKDIR /app
COPY pyproject.toml README.md ./
COPY models ./models
COPY exporter ./exporter
COPY service ./service
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu ".[train,export]" \
    && rm -rf build *.egg-info && useradd --system --uid 10001 --home /app vadv2
USER vadv2
VOLUME ["/data", "/runs"]
ENTRYPOINT ["vadv2-train"]

# ---- ray: Ray's own image plus our package, for KubeRay (docker/k8s/rayservice.yaml) ----------
# Ray's image runs as its non-root user "ray"; KubeRay starts the Ray processes, so no entry point.
FROM ${RAY_IMAGE} AS ray
WORKDIR /home/ray/vadv2
COPY --chown=ray pyproject.toml README.md ./
COPY --chown=ray models ./models
COPY --chown=ray exporter ./exporter
COPY --chown=ray service ./service
RUN pip install --no-cache-dir ".[ray]" && rm -rf build *.egg-info
EXPOSE 8000
