# Password authentication and access control, layered over docker-compose.yml, for a network
# whose traffic may be read (it is not encrypted) but where not everyone may join the run:
#
#   deploy/make-secrets.sh                       # once: random passwords under deploy/secrets/
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.passwords.yml up
#
# Across networks you do not trust, use docker-compose.secure.yml (mutual TLS) instead.
#
# The router only accepts sessions that authenticate with a user and password from its
# dictionary (zenoh user/password authentication), and its access-control rules
# (zenoh/router-secure.json5) let each user publish and read only what its role needs:
# `actor` publishes episodes and reads weights, `learner` publishes weights and samples the
# replay, `replay` stores episodes and answers sampling, `evaluator` reads weights and
# publishes evaluations, `observer` reads the stats. A process without credentials cannot
# connect at all. Passwords reach the containers as docker secrets (files), never as arguments.

x-secure-env: &secure-env
  TAP_CONFIG: ${TAP_CONFIG:-/opt/tap/configs/circle_square_crossq.toml}
  TAP_SET: ${TAP_SET:-}
  TAP_CONNECT: tcp/router:7447
  RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

services:
  router:
    command:
      - router
      - --zenoh-config
      - /opt/tap/zenoh/router-secure.json5
      - --cfg
      - 'transport/auth/usrpwd/dictionary_file:"/run/secrets/tap_users"'
    secrets: [tap_users]

  replay:
    environment:
      <<: *secure-env
      TAP_ZENOH_USER: replay
      TAP_ZENOH_PASSWORD_FILE: /run/secrets/tap_replay
    secrets: [tap_replay]

  learner:
    environment:
      <<: *secure-env
      OMP_NUM_THREADS: ${TAP_LEARNER_THREADS:-2}
      TAP_ZENOH_USER: learner
      TAP_ZENOH_PASSWORD_FILE: /run/secrets/tap_learner
    secrets: [tap_learner]

  evaluator:
    environment:
      <<: *secure-env
      TAP_ZENOH_USER: evaluator
      TAP_ZENOH_PASSWORD_FILE: /run/secrets/tap_evaluator
    secrets: [tap_evaluator]

  actor:
    environment:
      <<: *secure-env
      TAP_ZENOH_USER: actor
      TAP_ZENOH_PASSWORD_FILE: /run/secrets/tap_actor
    secrets: [tap_actor]

secrets:
  tap_users:
    file: ./secrets/users.txt
  tap_replay:
    file: ./secrets/replay
  tap_learner:
    file: ./secrets/learner
  tap_evaluator:
    file: ./secrets/evaluator
  tap_actor:
    file: ./secrets/actor
  tap_observer:
    file: ./secrets/observer
