# The companion beside a MAVLink router (MAVProxy), both on the host's network:
#
#   autopilot (SITL on tcp:127.0.0.1:5760, or a serial port) --> mavproxy
#       mavproxy --out udpout:127.0.0.1:14550 --> companion (udpin:0.0.0.0:14550, its default)
#       mavproxy --out udpout:127.0.0.1:14551 --> a ground station listening on UDP 14551
#
# The companion answers on the address MAVProxy sends from, and MAVProxy forwards its outputs
# (ATTITUDE_QUATERNION, GYRO_DRIFT_ESTIMATE, ...) to the autopilot.  MAVProxy does not relay
# between its --out links: the ground station on 14551 sees the autopilot's traffic, and the
# companion's only where the autopilot routes it onward (ArduPilot forwards broadcast messages
# to its other links, e.g. the telemetry radio).
#
#   tools/wheelhouse.sh                      # once, and after every change: the companion's wheels
#   AUTOPILOT=tcp:127.0.0.1:5760 docker compose up --build
#   AUTOPILOT=/dev/ttyACM0,921600 ...        # a flight controller on USB (add it under devices:)
#
# The accelerometer board must reach MAVProxy too (another --master, or its own --out to the
# companion's port).  tests/test_compose.py runs these two command lines against the simulator.
name: companion

services:
  mavproxy:
    build:
      context: .
      dockerfile_inline: |
        FROM python:3.11.7-slim-bookworm
        RUN pip install --no-cache-dir "MAVProxy==1.8.75" \
            && useradd --no-log-init --uid 10002 --create-home mavproxy
        USER 10002
        WORKDIR /home/mavproxy
    network_mode: host
    restart: unless-stopped
    command:
      - mavproxy.py
      - --master=${AUTOPILOT:-tcp:127.0.0.1:5760}
      - --out=udpout:127.0.0.1:14550
      - --out=udpout:127.0.0.1:14551
      - --non-interactive
      - --no-state
      - --default-modules=link

  companion:
    build: .
    image: companion
    network_mode: host
    restart: unless-stopped
    depends_on: [mavproxy]
    # the image's HEALTHCHECK (`companion health`) reports the service's own health
    command: [run, --config, /etc/companion/default.yaml]
    volumes:
      - companion-data:/var/lib/companion   # state.json, status.json, companion.tlog

volumes:
  companion-data:
