# The fuzzyforce console on simulated devices.
# Build from the repository root:  docker build -f docker/Dockerfile -t fuzzyforce .
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# libusb for real devices passed through with --device; harmless on simulated ones.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 1000 fuzzyforce
WORKDIR /opt/fuzzyforce

COPY pyproject.toml README.md ./
COPY core ./core
COPY drivers ./drivers
COPY app ./app
COPY static ./static
RUN python -m pip install . && rm -rf /opt/fuzzyforce/build

USER fuzzyforce
WORKDIR /home/fuzzyforce

# numba compiles the 1 kHz kernels once and keeps them on disk. The installed
# package is root's, so the cache lives in the user's home; building an Engine here
# compiles everything the loop uses, and a PoseCheck the two-site target check (the
# robot's site and the operator's replica), so the container starts in seconds.
ENV NUMBA_CACHE_DIR=/home/fuzzyforce/.cache/numba
RUN python -c "from app.console.loop.engine import Engine; from app.console.settings import Settings; Engine(Settings(viser=False).loop_options()).close()" \
 && python -c "from app.remote.robot_site import PoseCheck; from core.geometry import Scene; from core.kinematics import ArmGeometry; PoseCheck(ArmGeometry.default(), Scene.builtin('corridor'), 0.005)"

# 8000: the console. FastAPI also proxies the viser view under /viser/, so this
# one port is all a browser needs; viser itself listens on 8080 inside.
EXPOSE 8000

# Bound to 0.0.0.0 the console requires a token for every request: it prints
# `token: <token>` at start (docker logs), or takes FUZZYFORCE_TOKEN. Open
# http://HOST:8000/?token=<token> once; the browser then keeps a cookie.
CMD ["fuzzyforce", "serve", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8080"]
