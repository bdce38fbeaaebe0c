# One image for every service of docker-compose.yml: the labeling service, the Ray head and
# workers, the trainer and the oracle.
FROM python:3.11-slim

# Off-screen rendering of clips: OSMesa on a CPU, EGL on a GPU (the NVIDIA runtime adds the
# driver); curl for health checks.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libosmesa6 libegl1 libgl1 libgles2 libglib2.0-0 curl \
    && rm -rf /var/lib/apt/lists/*

# torch first, from the CPU index (the GPU profile builds with TORCH_INDEX=.../cu124): an
# unpinned torch would pull a CUDA build of several GB into every image.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --no-cache-dir "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"

WORKDIR /app
# The dependencies in a layer of their own, keyed on pyproject.toml alone: a change to the
# code rebuilds in seconds instead of downloading every dependency again.
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install --no-cache-dir -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY cbrlhf_core ./cbrlhf_core
COPY services ./services
RUN pip install --no-cache-dir --no-deps .
COPY webui ./webui
COPY configs ./configs

RUN useradd --create-home --uid 1000 cbrlhf && mkdir -p /data /runs && chown cbrlhf /data /runs
USER 1000
ENV CBRLHF_DATA_DIR=/data \
    CBRLHF_WEBUI_DIR=/app/webui \
    CBRLHF_RUNS_DIR=/runs \
    PYTHONUNBUFFERED=1
EXPOSE 8000
CMD ["cbrlhf", "--help"]
