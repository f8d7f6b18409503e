# bevsplit: one image for the three nodes (cloud, link, vehicle); docker-compose.yml runs them.
# BASE_IMAGE: any Debian/Ubuntu image with python3.11 (and its venv module) as `python`; the
# default is the official Python image. scripts/compose-e2e.sh passes one made by debootstrap.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

# Build tools for the draft-API libzmq (ZeroMQ's udp:// transport, RADIO/DISH) and pyzmq against it;
# headless EGL on Mesa for the world renderer (Panda3D), the vehicle's default camera frames.
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential cmake pkg-config dpkg-dev \
       libegl1 libgl1 libgl1-mesa-dri libgbm1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/bevsplit
# torch is pinned to 2.13.0. PyPI's default build of it is the CUDA one (several GB); pass
# --build-arg TORCH_INDEX_URL=<PyTorch's CPU wheel index> for the CPU-only build.
ARG TORCH_INDEX_URL=
# PIP_FIND_LINKS: a folder of wheels mounted into the build (scripts/compose-e2e.sh: /opt/wheels);
# PIP_CERT: a CA bundle mounted into the build, where the registry is reached through a TLS proxy.
ARG PIP_FIND_LINKS
ARG PIP_CERT
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.13.0

COPY pyproject.toml README.md ./
COPY bevsplit ./bevsplit
COPY common ./common
COPY vehicle ./vehicle
COPY cloud ./cloud
COPY link ./link
COPY asn1 ./asn1
COPY scripts ./scripts
RUN /opt/venv/bin/pip install --no-cache-dir . \
    && bash scripts/build-zmq-draft.sh /opt/venv \
    && bash scripts/install-nuscenes.sh /opt/venv

ENV PATH=/opt/venv/bin:$PATH \
    OMP_NUM_THREADS=1 \
    PYTHONUNBUFFERED=1 \
    BEVSPLIT_CACHE=/opt/bevsplit/cache
# The vehicle's default camera frames: the default world at the image sizes of micro (the trained
# model compose runs) and nano, rendered into the image once so that a container starts on it.
RUN python -c "from common.world.cache import default_world; print(default_world((126, 224))); print(default_world((252, 448)))"
# The uplink traces: the paper's Porto statistics x 1.4 (mean 36.12, std 16.94 Mbit/s, 654 s at
# 1 Hz), which the compose link replays, the same as the micro main job's (`bevsplit demo`); and
# x 4 (mean 103.2, std 48.4), the nano demo's.
RUN mkdir -p /opt/bevsplit/traces \
    && bevsplit trace synth --mean 36.12 --std 16.94 --out /opt/bevsplit/traces/porto-x1.4.csv >/dev/null \
    && bevsplit trace synth --mean 103.2 --std 48.4 --out /opt/bevsplit/traces/porto-x4.csv >/dev/null

CMD ["bevsplit", "--help"]
