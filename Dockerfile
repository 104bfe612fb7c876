# t2mem-serve image. CPU by default; for CUDA pass a CUDA base image and the matching torch index:
#   docker build -t t2mem .
#   docker build -t t2mem:cuda --build-arg BASE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 \
#       --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
#   docker run --rm -p 8000:8000 -p 50051:50051 [--gpus all] \
#       -v /etc/t2mem/secrets:/run/secrets/t2mem:ro t2mem --token-file /run/secrets/t2mem/tokens [--ckpt /ckpt ...]
# The server listens on every interface of the container, so it refuses to start without a token
# (exit 2) unless told --allow-unauthenticated. Give tokens as a file, one per line: mount its folder
# (as above; a folder, so a file replaced on the host shows through) or use a compose/swarm secret
# (it appears under /run/secrets/, e.g. -e T2MEM_TOKEN_FILE=/run/secrets/t2mem_tokens). Rotate
# without a restart: edit the file, then docker kill --signal HUP <container>. -e T2MEM_TOKEN works
# too, but docker inspect shows it.
# The install steps are the Makefile's ($(STAMP)): a venv in .venv, torch==2.13.0 first, then the
# project with its extras. Keep the two in step.
ARG BASE=python:3.11-slim
FROM ${BASE}

# Where torch==2.13.0 comes from (an extra index: the project's other dependencies come from PyPI).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_EXTRA_INDEX_URL=${TORCH_INDEX} \
    PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1

# CUDA base images carry no Python; the python image does. gcc builds the fused CPU memory
# write (t2mem/kernels/cpu_write.c) at start-up; without it serving writes use the torch form.
RUN (command -v python3 >/dev/null || (apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv)) \
    && (command -v cc >/dev/null || (apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev)) \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY . /app
RUN python3 -m venv .venv \
    && .venv/bin/python -m pip install --quiet --upgrade pip \
    && .venv/bin/python -m pip install --quiet torch==2.13.0 \
    && .venv/bin/python -m pip install --quiet -e '.[server,sim,dev]'
ENV PATH=/app/.venv/bin:$PATH

EXPOSE 8000 50051
# Liveness over plain HTTP inside the container (with --tls-cert, probe https instead).
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"

# Inside a container the server must listen beyond loopback, hence needs a token: pass
# --token-file (or -e T2MEM_TOKEN_FILE); without one it exits 2 naming the ways out.
ENTRYPOINT ["t2mem-serve", "--host", "0.0.0.0", "--http-port", "8000", "--grpc-port", "50051"]
