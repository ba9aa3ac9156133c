# The whole system on one machine:
#
#   deploy/build-image.sh                                  # once: builds tap:latest
#   docker compose -f deploy/docker-compose.yml up         # Compose v2 (or: docker-compose, v1)
#   docker compose -f deploy/docker-compose.yml up --scale actor=4
#
# TAP_CONFIG names the training configuration inside the image (default: CircleSquare
# TAP-CrossQ); TAP_SET overrides fields, several separated by ';' (`TAP_SET='run.name=a;
# task.total_env_steps=50000'`). Run data (replay log and checkpoint, learner checkpoints,
# metrics) lives in the named volume `runs`. The router's port is published on the host's
# loopback only (TAP_BIND, default 127.0.0.1; TAP_PORT, default 7447): this file has no
# authentication, so anyone who reaches the port can feed episodes or weights into the run.
# Actors on other hosts need TAP_BIND=0.0.0.0, which deploy/README.md says how to do safely.
#
# Topology: a bare zenoh router is the rendezvous, and every role is a client of it. A
# separate router (rather than the replay listening, as `tap train` does) keeps the other
# roles connected while the replay restarts, and is where access control is enforced
# (docker-compose.secure.yml: mutual TLS; docker-compose.passwords.yml: passwords).

x-tap: &tap
  image: ${TAP_IMAGE:-tap:latest}
  init: true
  restart: unless-stopped
  stop_grace_period: 30s
  volumes:
    - runs:/var/lib/tap
  environment: &tap-env
    TAP_CONFIG: ${TAP_CONFIG:-/opt/tap/configs/circle_square_crossq.toml}
    TAP_SET: ${TAP_SET:-}
    TAP_CONNECT: tcp/router:7447
    RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

services:
  router:
    image: ${TAP_IMAGE:-tap:latest}
    init: true
    restart: unless-stopped
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    environment:
      RUST_LOG: ${RUST_LOG:-info,zenoh=warn}
    ports:
      - "${TAP_BIND:-127.0.0.1}:${TAP_PORT:-7447}:7447"

  replay:
    <<: *tap
    command: ["replay"]
    depends_on: [router]

  learner:
    <<: *tap
    command: ["learner"]
    depends_on: [router]
    environment:
      <<: *tap-env
      # libtorch's intra-op threads (the image sets 1 for the other roles).
      OMP_NUM_THREADS: ${TAP_LEARNER_THREADS:-2}

  evaluator:
    <<: *tap
    command: ["evaluator"]
    depends_on: [router]

  actor:
    <<: *tap
    command: ["actor"]
    depends_on: [router]

volumes:
  runs:
