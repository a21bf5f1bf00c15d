# PTN on a Docker Swarm: the learner pinned to the node labelled ptn.learner=true, actor
# replicas spread over the nodes, the evaluator beside them.
#
#   docker node update --label-add ptn.learner=true <learner-node>
#   docker stack deploy -c stack.yaml ptn          (every node needs the ptn:latest image:
#                                                   docker save ptn:latest | ssh node docker load)
#   docker service scale ptn_actor=8
#
# Same settings as compose.yaml, through the same environment variables.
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
    command: >-
      train --listen 0.0.0.0:50051 --metrics-listen 0.0.0.0:9100
      --run-dir /var/lib/ptn/runs/${PTN_RUN:-Hopper-v4-ptn} --resume-if-exists
      --env ${PTN_ENV:-Hopper-v4} --algo ${PTN_ALGO:-ptn} --steps ${PTN_STEPS:-1000000}
      --mode ${PTN_MODE:-async} --max-staleness ${PTN_MAX_STALENESS:-1}
      --set num_envs=1 --token-file /run/secrets/ptn_token
      --tls-cert /run/secrets/ptn_server_cert --tls-key /run/secrets/ptn_server_key
    volumes:
      - runs:/var/lib/ptn/runs
    ports:
      - target: 9100
        published: ${PTN_LEARNER_METRICS_PORT:-9100}
        mode: host
    healthcheck:
      test: ["CMD", "/opt/ptn/bin/ptn", "health", "--addr", "https://127.0.0.1:50051", "--tls-ca", "/run/secrets/ptn_ca"]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 20s
    stop_grace_period: 60s
    deploy:
      replicas: 1
      # Actors reach the learner's own address (no virtual IP in between): long-lived gRPC
      # streams gain nothing from IPVS balancing over one replica.
      endpoint_mode: dnsrr
      placement:
        constraints: [node.labels.ptn.learner == true]
      restart_policy:
        condition: on-failure

  actor:
    <<: *ptn
    command: >-
      actor --learner https://learner:50051 --tls-ca /run/secrets/ptn_ca
      --num-envs ${PTN_ACTOR_ENVS:-1} --token-file /run/secrets/ptn_token
    deploy:
      replicas: ${PTN_ACTORS:-4}
      placement:
        preferences:
          - spread: node.id
      # Told by the learner when the run is finished, an actor exits 0 and stays down.
      restart_policy:
        condition: on-failure
        delay: 2s

  evaluator:
    <<: *ptn
    command: >-
      evaluator --learner https://learner:50051 --tls-ca /run/secrets/ptn_ca
      --listen 0.0.0.0:50052 --metrics-listen 0.0.0.0:9101 --token-file /run/secrets/ptn_token
      --tls-cert /run/secrets/ptn_server_cert --tls-key /run/secrets/ptn_server_key
    ports:
      - target: 50052
        published: ${PTN_EVALUATOR_PORT:-50052}
        mode: host
    healthcheck:
      test: ["CMD", "/opt/ptn/bin/ptn", "health", "--addr", "https://127.0.0.1:50052", "--tls-ca", "/run/secrets/ptn_ca"]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 30s
    deploy:
      replicas: 1
      restart_policy:
        condition: any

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
