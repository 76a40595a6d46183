# The rig's image: etcs-emulator, etcs-controller and etcs-hil on PATH, as a non-root user.
#
#   docker build -f docker/Dockerfile -t etcs-hil .            (from the repository's root)
#
# Two stages on one base: the first builds wheels of the project and every dependency and
# installs them into a virtual environment; the second copies only that environment, so it
# needs no compiler, no pip and no network. BASE_IMAGE is any image with Python >= 3.10 and
# its venv module (the official slim image by default; the tests use a Debian base made
# locally, as no registry is reachable there). PIP_OPTIONS reaches pip in the first stage:
# "--no-index --find-links /src/docker/wheelhouse" builds with no network from wheels put in
# docker/wheelhouse/ beforehand (pip wheel . setuptools -w docker/wheelhouse).
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ARG PIP_OPTIONS=""
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
COPY pyproject.toml README.md /src/
COPY dbc /src/dbc
COPY emulator /src/emulator
COPY controller /src/controller
COPY hil /src/hil
COPY etcs_common /src/etcs_common
COPY docker /src/docker
RUN python3 -m venv /opt/etcs \
    && /opt/etcs/bin/pip wheel --quiet --wheel-dir /wheels ${PIP_OPTIONS} /src \
    && /opt/etcs/bin/pip install --quiet --no-index --find-links /wheels etcs-hil \
    && /opt/etcs/bin/pip uninstall --quiet --yes pip setuptools \
    && find /opt/etcs -depth -type d -name tests -path '*/site-packages/*' -exec rm -rf {} + \
    && /opt/etcs/bin/python -m compileall -q -j 0 /opt/etcs/lib \
    && /opt/etcs/bin/etcs-hil --version

FROM ${BASE_IMAGE}
ARG VERSION=0.1.0
ARG REVISION=unknown
ARG SOURCE=unknown
LABEL org.opencontainers.image.title="etcs-hil" \
      org.opencontainers.image.description="CAN-bus hardware-in-the-loop emulator for electronic throttle bodies" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.revision="${REVISION}" \
      org.opencontainers.image.source="${SOURCE}" \
      org.opencontainers.image.licenses="MIT"
RUN useradd --uid 10001 --user-group --home-dir /rig --no-create-home --shell /usr/sbin/nologin etcs \
    && mkdir -p /rig/out && chown etcs:etcs /rig/out
COPY --from=build /opt/etcs /opt/etcs
COPY scenarios /rig/scenarios
# HOME, matplotlib's and numba's caches in /tmp: the container may run as any user (--user).
ENV PATH=/opt/etcs/bin:${PATH} \
    HOME=/tmp \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/tmp/numba \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    ETCS_HEARTBEAT=/tmp/etcs-heartbeat
WORKDIR /rig
USER etcs
# Healthy while the node's loop touches $ETCS_HEARTBEAT (every 0.5 s: etcs-emulator,
# etcs-controller, etcs-hil run and etcs-hil record do); one-shot commands have none.
HEALTHCHECK --interval=5s --timeout=3s --start-period=30s --retries=2 \
    CMD ["python3", "-m", "etcs_common.heartbeat", "--max-age", "5"]
CMD ["etcs-hil", "--help"]
