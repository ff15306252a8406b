# One image for the labeling service, the trainer and the scripted teacher (docker-compose.yml
# runs all three from it). CPU only: torch's CPU build, MuJoCo rendering through Mesa's
# software EGL. See docs/deploy.md.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# MuJoCo's off-screen rendering through EGL (the same packages as scripts/setup.sh). No ffmpeg:
# imageio-ffmpeg ships its own binary.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libegl1 libopengl0 libgl1-mesa-dri \
 && rm -rf /var/lib/apt/lists/*

# torch's CPU build first, in its own layer: a plain `torch` from PyPI would pull the CUDA wheels.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

# The project, with the trainer's packages (torch>=2.13 is already satisfied by the CPU build).
WORKDIR /src
COPY pyproject.toml README.md ./
COPY server ./server
COPY trainer ./trainer
COPY launcher ./launcher
COPY webui ./webui
COPY migrations ./migrations
RUN pip install '.[trainer]'

# Everything the containers write lives under /data: the videos (/data/media), the trainer's run
# folders (/data/runs) and, without PostgreSQL, the SQLite file. The folders are made here, owned
# by the service user, so that named volumes mounted on them start out writable by that user.
RUN groupadd --system --gid 10001 rlhf \
 && useradd --system --uid 10001 --gid rlhf --create-home --home-dir /home/rlhf rlhf \
 && mkdir -p /data/media /data/runs \
 && chown -R rlhf:rlhf /data

ENV MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    RLHF_DATABASE_URL=sqlite:////data/rlhf.sqlite3 \
    RLHF_MEDIA_DIR=/data/media

WORKDIR /data
USER 10001:10001

EXPOSE 8000
# /healthz answers 200 when the service and its database answer; urlopen raises (exit 1) otherwise.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]

CMD ["rlhf", "serve", "--host", "0.0.0.0", "--port", "8000"]
