# Mutual TLS and access control, layered over docker-compose.yml:
#
#   deploy/make-tls.sh                           # once: a CA and certificates under deploy/tls/
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.secure.yml up
#
# Every link is TLS, and the router accepts only sessions whose client certificate the
# deployment's CA signed (`tap deploy tls`, see deploy/README.md). Its access rules
# (deploy/tls/router-tls.json5, made from zenoh/router-secure.json5) identify each session by its
# certificate's common name and let it publish and read only what its role needs: `replay`,
# `learner`, `evaluator` and `observer` have a certificate each; the actor service's replicas
# share `actor-pool`, which may publish episodes under any id (as every actor may with
# passwords); an actor with its own certificate (`--actor ID` to make-tls.sh) may publish only
# under its id. A process without a certificate from this CA cannot connect at all, and nothing
# crosses the network in plaintext. Certificates and keys reach the containers as docker
# secrets (files under /run/secrets), never as arguments; the CA's key is not mounted. They are
# read from deploy/tls/, or from TAP_TLS_DIR (`make-tls.sh --dir DIR`).
#
# With a sharded replay, generate the shards' override with `compose-shards.sh --tls N` and
# list it last.

x-tls-env: &tls-env
  TAP_CONFIG: ${TAP_CONFIG:-/opt/tap/configs/circle_square_crossq.toml}
  TAP_SET: ${TAP_SET:-}
  TAP_CONNECT: tls/router:7447
  TAP_TLS_CA: /run/secrets/ca.pem
  RUST_LOG: ${RUST_LOG:-info,zenoh=warn}

services:
  router:
    command: ["router", "--zenoh-config", "/run/secrets/router-tls.json5"]
    secrets: [ca.pem, router.pem, router.key, router-tls.json5]

  replay:
    environment:
      <<: *tls-env
      TAP_TLS_CERT: /run/secrets/replay.pem
      TAP_TLS_KEY: /run/secrets/replay.key
    secrets: [ca.pem, replay.pem, replay.key]

  learner:
    environment:
      <<: *tls-env
      OMP_NUM_THREADS: ${TAP_LEARNER_THREADS:-2}
      TAP_TLS_CERT: /run/secrets/learner.pem
      TAP_TLS_KEY: /run/secrets/learner.key
    secrets: [ca.pem, learner.pem, learner.key]

  evaluator:
    environment:
      <<: *tls-env
      TAP_TLS_CERT: /run/secrets/evaluator.pem
      TAP_TLS_KEY: /run/secrets/evaluator.key
    secrets: [ca.pem, evaluator.pem, evaluator.key]

  actor:
    environment:
      <<: *tls-env
      TAP_TLS_CERT: /run/secrets/actor-pool.pem
      TAP_TLS_KEY: /run/secrets/actor-pool.key
    secrets: [ca.pem, actor-pool.pem, actor-pool.key]

secrets:
  ca.pem:
    file: ${TAP_TLS_DIR:-./tls}/ca.pem
  router.pem:
    file: ${TAP_TLS_DIR:-./tls}/router.pem
  router.key:
    file: ${TAP_TLS_DIR:-./tls}/router.key
  router-tls.json5:
    file: ${TAP_TLS_DIR:-./tls}/router-tls.json5
  replay.pem:
    file: ${TAP_TLS_DIR:-./tls}/replay.pem
  replay.key:
    file: ${TAP_TLS_DIR:-./tls}/replay.key
  learner.pem:
    file: ${TAP_TLS_DIR:-./tls}/learner.pem
  learner.key:
    file: ${TAP_TLS_DIR:-./tls}/learner.key
  evaluator.pem:
    file: ${TAP_TLS_DIR:-./tls}/evaluator.pem
  evaluator.key:
    file: ${TAP_TLS_DIR:-./tls}/evaluator.key
  actor-pool.pem:
    file: ${TAP_TLS_DIR:-./tls}/actor-pool.pem
  actor-pool.key:
    file: ${TAP_TLS_DIR:-./tls}/actor-pool.key
