# bevsplit end to end: vehicle -> link shaper -> cloud, each node a container of the same image.
#   bevsplit keys generate --vehicles 1 --out keys/keys.json     (once: the pre-shared keys)
#   docker compose up --build        (the vehicle's run lands in ./runs/vehicle)
# Secure by default: the three nodes read ./keys/keys.json (mounted read-only, mode 0600) and
# authenticate every datagram with it (the link relays only what authenticates); without keys
# every node refuses to start and says so. The cloud's replay marks persist in ./runs.
# Every node is configured by its BEVSPLIT_<NODE>_* environment variables (pydantic settings; the
# names are the CLI flags'). tests/test_compose.py runs these services' commands as local processes
# with the service names mapped to 127.0.0.1, so this file cannot drift from the code;
# scripts/compose-e2e.sh runs it on a real engine (podman). The data plane is ZeroMQ's UDP
# transport (zmq+udp://; each node replies to a configured address, since ZeroMQ carries no source
# address). stop_grace_period: `docker compose stop` sends SIGTERM and waits this long before
# SIGKILL, so every node writes its exit summary. The nodes run what the README's main job runs:
# the trained micro model with its shipped checkpoint (micro-world) on the rendered world, 4 Hz
# against a 250 ms bound, over the Porto trace x 1.4, on the torch engine (the image has no ONNX
# Runtime) with the profile measured on it (micro-world-cpu). GPU: docker-compose.gpu.yml (see docs/guides/compose.md).

x-node: &node
  build: .
  image: bevsplit:latest
  stop_grace_period: 60s

services:
  cloud:
    <<: *node
    command: ["bevsplit", "cloud", "serve"]
    environment:
      BEVSPLIT_CLOUD_LISTEN: zmq+udp://0.0.0.0:47001
      BEVSPLIT_CLOUD_REPLY_TO: zmq+udp://link:47003
      BEVSPLIT_CLOUD_STATUS: tcp://0.0.0.0:47101
      BEVSPLIT_CLOUD_PUB: tcp://0.0.0.0:47201
      BEVSPLIT_CLOUD_MODEL: micro
      BEVSPLIT_CLOUD_CHECKPOINT: micro-world
      BEVSPLIT_CLOUD_THREADS: "1"
      BEVSPLIT_CLOUD_HMAC_KEYS: /keys/keys.json
      BEVSPLIT_CLOUD_REPLAY_STATE: /runs/cloud-replay.json
      BEVSPLIT_CLOUD_SUMMARY: /runs/cloud.json
    volumes:
      - ./runs:/runs
      - ./keys:/keys:ro

  link:
    <<: *node
    command: ["bevsplit", "link", "run"]
    depends_on: [cloud]
    environment:
      BEVSPLIT_LINK_VEHICLE_LISTEN: zmq+udp://0.0.0.0:47000
      BEVSPLIT_LINK_VEHICLE_PEER: zmq+udp://vehicle:47002
      BEVSPLIT_LINK_CLOUD: zmq+udp://cloud:47001
      BEVSPLIT_LINK_CLOUD_LISTEN: zmq+udp://0.0.0.0:47003
      BEVSPLIT_LINK_STATUS: tcp://0.0.0.0:47100
      BEVSPLIT_LINK_UP_TRACE: /opt/bevsplit/traces/porto-x1.4.csv
      BEVSPLIT_LINK_UP_BUDGET: "1.0"
      BEVSPLIT_LINK_UP_DELAY_MS: "5"
      BEVSPLIT_LINK_UP_QUEUE_BYTES: "67108864"
      BEVSPLIT_LINK_DOWN_MBPS: "50"
      BEVSPLIT_LINK_DOWN_DELAY_MS: "5"
      BEVSPLIT_LINK_SUMMARY: /runs/link.json
      BEVSPLIT_LINK_HMAC_KEYS: /keys/keys.json
    volumes:
      - ./runs:/runs
      - ./keys:/keys:ro

  vehicle:
    <<: *node
    command: ["bevsplit", "vehicle", "run"]
    depends_on: [cloud, link]
    environment:
      BEVSPLIT_VEHICLE_CLOUD: zmq+udp://link:47000
      BEVSPLIT_VEHICLE_LISTEN: zmq+udp://0.0.0.0:47002
      BEVSPLIT_VEHICLE_STATUS: tcp://0.0.0.0:47102
      BEVSPLIT_VEHICLE_MODEL: micro
      BEVSPLIT_VEHICLE_CHECKPOINT: micro-world
      BEVSPLIT_VEHICLE_PROFILE: micro-world-cpu
      BEVSPLIT_VEHICLE_THREADS: "1"
      BEVSPLIT_VEHICLE_PERIOD_MS: "250"
      BEVSPLIT_VEHICLE_LAT_MAX_MS: "250"
      BEVSPLIT_VEHICLE_ESTIMATOR: conservative
      BEVSPLIT_VEHICLE_DURATION_S: "120"
      BEVSPLIT_VEHICLE_TRACE: /opt/bevsplit/traces/porto-x1.4.csv
      BEVSPLIT_VEHICLE_OUT: /runs/vehicle
      BEVSPLIT_VEHICLE_VEHICLE_ID: "1"
      BEVSPLIT_VEHICLE_HMAC_KEYS: /keys/keys.json
    volumes:
      - ./runs:/runs
      - ./keys:/keys:ro
