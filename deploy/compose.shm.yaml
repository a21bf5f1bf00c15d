# Actors on the learner's host exchange segments and weights through iceoryx2 shared memory
# instead of gRPC (registration stays on gRPC):
#
#   docker compose -f compose.yaml -f compose.shm.yaml up --scale actor=2
#
# The actors join the learner's IPC namespace, and with it its /dev/shm (sized for the
# segment and weights pools), and share iceoryx2's service directory through a volume.
version: "3.8"

services:
  learner:
    ipc: shareable
    shm_size: "1gb"
    volumes:
      - iceoryx2:/tmp/iceoryx2

  actor:
    command: >-
      actor --learner https://learner:50051 --tls-ca /run/secrets/ptn_ca
      --num-envs ${PTN_ACTOR_ENVS:-1} --transport shm --token-file /run/secrets/ptn_token
    ipc: "service:learner"
    volumes:
      - iceoryx2:/tmp/iceoryx2

volumes:
  iceoryx2:
