# One image for the labeling service, the trainer and the scripted teacher (docker-compose.yml
# runs all three from it). CPU only: torch's CPU build, MuJoCo rendering through Mesa's
# software EGL. See docs/deploy.md.
#
# Two build arguments for a machine without a container registry or without PyTorch's wheel
# index (docs/deploy.md, "Without a registry"; `make test-deploy` builds it that way):
#   BASE_IMAGE  the image to start from (default python:3.11-slim; it needs `python` and `pip`)
#   WHEELS      a directory of wheels, as a URL or a path pip can read (for example
#               http://127.0.0.1:8765/ served from the host during `docker build --network host`):
#               torch and every other package are then installed from it alone, with no index
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ARG WHEELS=

# The image's settings, port, health check and command come first: they change nothing on disk,
# and every step after the large pip layers costs a copy of the whole tree on the storage
# drivers that snapshot by copying (vfs, as on the machine `make test-deploy` was run on).
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    RLHF_DATABASE_URL=sqlite:////data/rlhf.sqlite3 \
    RLHF_MEDIA_DIR=/data/media
EXPOSE 8000
# /healthz answers 200 when the service and its database answer; urlopen raises (exit 1) otherwise.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
CMD ["rlhf", "serve", "--host", "0.0.0.0", "--port", "8000"]

# MuJoCo's off-screen rendering through EGL (the same packages as scripts/setup.sh). No ffmpeg:
# imageio-ffmpeg ships its own binary.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libegl1 libopengl0 libgl1-mesa-dri \
 && rm -rf /var/lib/apt/lists/*

# Everything the containers write lives under /data: the videos (/data/media), the trainer's run
# folders (/data/runs) and, without PostgreSQL, the SQLite file. The folders are made here, owned
# by the service user, so that named volumes mounted on them start out writable by that user.
RUN groupadd --system --gid 10001 rlhf \
 && useradd --system --uid 10001 --gid rlhf --create-home --home-dir /home/rlhf rlhf \
 && mkdir -p /data/media /data/runs /src \
 && chown -R rlhf:rlhf /data
WORKDIR /src

# torch's CPU build first, in its own layer: a plain `torch` from PyPI would pull the CUDA wheels.
RUN if [ -n "$WHEELS" ]; then pip install --no-index --find-links "$WHEELS" torch==2.13.0; \
    else pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu; fi

# The project, with the trainer's packages (torch>=2.13 is already satisfied by the CPU build).
# The build context is the sources alone (.dockerignore lets nothing else in), copied in one step.
COPY . .
RUN if [ -n "$WHEELS" ]; then export PIP_NO_INDEX=1 PIP_FIND_LINKS="$WHEELS"; fi; \
    pip install '.[trainer]'

WORKDIR /data
USER 10001:10001
