# What python:3.11-slim gives the project's Dockerfile, made from Debian bookworm's own Python
# (3.11) for a machine that cannot pull from a registry: `python` and `pip` on PATH, from a
# virtual environment in /opt/venv. FROM: the `debootstrap` import that scripts/deploy-env.sh makes.
ARG DEBIAN_IMAGE=rlhf-debian:bookworm
FROM ${DEBIAN_IMAGE}
RUN python3 -m venv /opt/venv && /opt/venv/bin/pip --version
ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    LANG=C.UTF-8
CMD ["python3"]
