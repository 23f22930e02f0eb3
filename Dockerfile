# companion: the drift-compensation service, for a companion computer or a container beside SITL.
#   tools/wheelhouse.sh                 # wheels/: the package and its dependencies (needs PyPI once)
#   docker build -t companion .         # BuildKit (RUN --mount); installs from wheels/ only, no network
#   docker run --rm --network host -v companion-data:/var/lib/companion companion \
#       run --config /etc/companion/default.yaml --link udpin:0.0.0.0:14550
# Any base with python3 (3.11, the wheels' version) and its venv module works in place of the
# official image: `podman build --from <image>` replaces the FROM below.
FROM python:3.11.7-slim-bookworm

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:$PATH

# The wheelhouse is bind-mounted for the install only, so it is not a layer of the image; its
# list of checksums is copied first so that changed wheels invalidate the build cache.
COPY wheels/SHA256SUMS /tmp/SHA256SUMS
WORKDIR /tmp/wheels
RUN --mount=type=bind,source=wheels,target=/tmp/wheels \
    sha256sum --check --quiet /tmp/SHA256SUMS \
    && python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir --no-index --find-links /tmp/wheels /tmp/wheels/companion-*.whl \
    && groupadd --gid 10001 companion \
    && useradd --no-log-init --uid 10001 --gid 10001 --home-dir /var/lib/companion --create-home companion \
    && rm /tmp/SHA256SUMS
COPY config /etc/companion
# Inside the image the default config keeps its state, status and tlog in the volume.
COPY config/container.yaml /etc/companion/default.yaml

USER 10001:10001
WORKDIR /var/lib/companion
VOLUME ["/var/lib/companion"]
# MAVLink from the autopilot or a router (udpin on the default config's port).
EXPOSE 14550/udp
# The service's own health (service.status_file, rewritten every second), not just "a process runs".
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["companion", "health", "--status-file", "/var/lib/companion/status.json", "--max-age", "5"]
ENTRYPOINT ["companion"]
CMD ["run", "--config", "/etc/companion/default.yaml"]
