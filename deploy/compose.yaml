# PTN as services: a learner, scalable actors and the tree-planning evaluator.
#
#   deploy/image.sh                           # build ptn:latest (the shared secret, certificates)
#   cd deploy && docker compose up            # or docker-compose up; --scale actor=4
#
# Configuration through the environment (or a .env file beside this one); defaults train
# PTN (d = 2) on Hopper-v4 for 1M steps and serve evaluation queries on localhost:50052.
version: "3.8"

x-ptn: &ptn
  image: ${PTN_IMAGE:-ptn:latest}
  # The shared token, and TLS on every link: the CA that signed the servers' certificate
  # (deploy/certs.sh makes a first set; replace them with your own).
  secrets: [ptn_token, ptn_ca, ptn_server_cert, ptn_server_key]
  environment:
    RUST_LOG: ${RUST_LOG:-info}
    PTN_LOG_FORMAT: ${PTN_LOG_FORMAT:-text}

services:
  learner:
    <<: *ptn
    # Asynchronous by default: the number of actors changes under --scale, and every actor's
    # segments are learned from (up to one version old). PTN_MODE=sync runs the paper's
    # algorithm exactly (each version learns from one actor's n steps; the rest are dropped).
    command: >-
      train --listen 0.0.0.0:50051 --metrics-listen 0.0.0.0:9100
      --run-dir /var/lib/ptn/runs/${PTN_RUN:-Hopper-v4-ptn} --resume-if-exists
      --config /etc/ptn/train.toml
      --env ${PTN_ENV:-Hopper-v4} --algo ${PTN_ALGO:-ptn} --steps ${PTN_STEPS:-1000000}
      --mode ${PTN_MODE:-async} --max-staleness ${PTN_MAX_STALENESS:-1}
      --token-file /run/secrets/ptn_token
      --tls-cert /run/secrets/ptn_server_cert --tls-key /run/secrets/ptn_server_key
    volumes:
      - runs:/var/lib/ptn/runs
      - ./config:/etc/ptn:ro
    ports:
      - "127.0.0.1:${PTN_LEARNER_METRICS_PORT:-9100}:9100"
    healthcheck:
      test: ["CMD", "/opt/ptn/bin/ptn", "health", "--addr", "https://127.0.0.1:50051", "--tls-ca", "/run/secrets/ptn_ca"]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 20s
    # A finished run exits 0 and stays down; a crash restarts it, resuming the checkpoint.
    restart: on-failure
    # SIGTERM: the iteration in progress finishes and a final checkpoint is written.
    stop_grace_period: 60s

  actor:
    <<: *ptn
    command: >-
      actor --learner https://learner:50051 --tls-ca /run/secrets/ptn_ca
      --num-envs ${PTN_ACTOR_ENVS:-1} --token-file /run/secrets/ptn_token
    depends_on: [learner]
    # Told by the learner when the run is finished, an actor exits 0 and stays down.
    restart: on-failure

  evaluator:
    <<: *ptn
    command: >-
      evaluator --learner https://learner:50051 --tls-ca /run/secrets/ptn_ca
      --listen 0.0.0.0:50052 --metrics-listen 0.0.0.0:9101 --token-file /run/secrets/ptn_token
      --tls-cert /run/secrets/ptn_server_cert --tls-key /run/secrets/ptn_server_key
    ports:
      - "${PTN_EVALUATOR_ADDR:-127.0.0.1}:${PTN_EVALUATOR_PORT:-50052}:50052"
      - "127.0.0.1:${PTN_EVALUATOR_METRICS_PORT:-9101}:9101"
    healthcheck:
      test: ["CMD", "/opt/ptn/bin/ptn", "health", "--addr", "https://127.0.0.1:50052", "--tls-ca", "/run/secrets/ptn_ca"]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 30s
    depends_on: [learner]
    restart: unless-stopped

volumes:
  runs:

secrets:
  ptn_token:
    file: ./secrets/ptn_token
  ptn_ca:
    file: ./secrets/ca.pem
  ptn_server_cert:
    file: ./secrets/server.pem
  ptn_server_key:
    file: ./secrets/server.key
