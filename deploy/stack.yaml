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
  secrets: [ptn_token]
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
    volumes:
      - runs:/var/lib/ptn/runs
    ports:
      - target: 9100
        published: ${PTN_LEARNER_METRICS_PORT:-9100}
        mode: host
    healthcheck:
      test: ["CMD", "/opt/ptn/bin/ptn", "health", "--addr", "http://127.0.0.1:50051"]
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
      actor --learner http://learner:50051 --num-envs ${PTN_ACTOR_ENVS:-1}
      --token-file /run/secrets/ptn_token
    deploy:
      replicas: ${PTN_ACTORS:-4}
      placement:
        preferences:
          - spread: node.id
      restart_policy:
        condition: any
        delay: 2s

  evaluator:
    <<: *ptn
    command: >-
      evaluator --learner http://learner:50051 --listen 0.0.0.0:50052
      --metrics-listen 0.0.0.0:9101 --token-file /run/secrets/ptn_token
    ports:
      - target: 50052
        published: ${PTN_EVALUATOR_PORT:-50052}
        mode: host
    healthcheck:
      test: ["CMD", "/opt/ptn/bin/ptn", "health", "--addr", "http://127.0.0.1:50052"]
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
