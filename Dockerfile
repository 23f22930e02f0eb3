# companion: the drift-compensation service, for a companion computer or a container beside SITL.
#   docker build -t companion .
#   docker run --rm --network host companion run --config /etc/companion/default.yaml --link udpin:0.0.0.0:14550
FROM python:3.11.7-slim-bookworm

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1

WORKDIR /opt/companion
COPY pyproject.toml README.md ./
COPY companion ./companion
RUN pip install --no-cache-dir . \
    && useradd --system --uid 10001 --home-dir /var/lib/companion --create-home companion
COPY config /etc/companion

USER companion
WORKDIR /var/lib/companion
# MAVLink from the autopilot or a router (udpin on the default config's port).
EXPOSE 14550/udp
ENTRYPOINT ["companion"]
CMD ["run", "--config", "/etc/companion/default.yaml"]
