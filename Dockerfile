# cade runtime image: the torch-free runtime (onnxruntime, numpy, OpenCV, FastAPI, ...), the
# shipped model bundle and the sample video. Build and run:
#   docker build -t cade-runtime .
#   docker run --rm -v "$PWD/out:/home/cade/cade-out" cade-runtime \
#       --video sim/assets/sample_river.mp4
#   docker run --rm -p 8080:8080 cade-runtime --video sim/assets/sample_river.mp4 \
#       --http 0.0.0.0:8080
# The server binds 127.0.0.1 unless told otherwise; the HEALTHCHECK expects --http on port
# 8080 (set CADE_HEALTH_URL for another address) and reports healthy only while it answers.

FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY runtime runtime
COPY shield shield
COPY server server
COPY sim sim
COPY export export
# A wheel of the project alone; its dependencies are resolved in the final stage.
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    CADE_HEALTH_URL=http://127.0.0.1:8080/healthz
# Base dependencies only (no [train] extra: no torch). The wheel carries the shipped bundle
# (runtime/bundles/default) as package data.
COPY --from=build /wheels /wheels
RUN pip install /wheels/*.whl && rm -rf /wheels
RUN useradd --create-home --uid 10001 cade
USER cade
WORKDIR /home/cade
COPY --chown=cade:cade sim/assets/sample_river.mp4 sim/assets/sample_river.mp4
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; sys.exit(0 if urllib.request.urlopen(os.environ['CADE_HEALTH_URL'], timeout=2).status == 200 else 1)"]
EXPOSE 8080
ENTRYPOINT ["cade-runtime"]
CMD ["--help"]
