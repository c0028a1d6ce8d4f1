# docker compose -f docker/compose.yaml up --build
#
# One image, two services: `head` starts a Ray head and serves on http://127.0.0.1:8000 (the
# host's loopback only) from shards placed across the Ray nodes; `worker` is a second Ray node
# that joins it (`docker compose ... up --scale worker=3` for more). Both mount the named volume
# `hybrid-impulse-data` at /data: the model registry and the worlds' snapshots live there, where
# every shard can read them. The deferral buffer is SQLite on that volume unless
# HYBRID_IMPULSE_BUFFER_URL names a PostgreSQL database (postgresql://...), which shards on
# other machines would need. Put the CPU torch 2.13.0 wheel in docker/wheels/ first (see
# docker/wheels/README.md), or point TORCH_WHEELS elsewhere inside the repository.
x-image: &image
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      TORCH_WHEELS: ${TORCH_WHEELS:-docker/wheels}
  image: hybrid-impulse:0.1.0
  init: true  # reaps Ray's and the retraining's processes; forwards SIGTERM
  shm_size: 512m  # Ray's object store lives in /dev/shm (kept small below)
  volumes:
    - hybrid-impulse-data:/data
  restart: unless-stopped

services:
  head:
    <<: *image
    command: ["sh", "-c", "ray start --head --port=6379 --num-cpus=${HYBRID_IMPULSE_HEAD_CPUS:-2} \
               --object-store-memory=100000000 --include-dashboard=false --disable-usage-stats \
               && exec hybrid-impulse serve --ray-address 127.0.0.1:6379 --shards ${HYBRID_IMPULSE_SHARDS:-2}"]
    ports:
      - "127.0.0.1:${HYBRID_IMPULSE_HOST_PORT:-8000}:8000"
    environment:
      # Set it to require `Authorization: Bearer <token>` on the learner's train and activate routes.
      HYBRID_IMPULSE_LEARNER_TOKEN: ${HYBRID_IMPULSE_LEARNER_TOKEN:-}
      HYBRID_IMPULSE_MAX_WORLDS: ${HYBRID_IMPULSE_MAX_WORLDS:-256}
      HYBRID_IMPULSE_BUFFER_URL: ${HYBRID_IMPULSE_BUFFER_URL:-}
    stop_grace_period: 30s

  worker:
    <<: *image
    depends_on: [head]
    # A node of the head's cluster: the ingress places shards here too, and moves their worlds
    # to a live shard if this container stops.
    command: ["sh", "-c", "ray start --address=head:6379 --num-cpus=${HYBRID_IMPULSE_WORKER_CPUS:-2} \
               --object-store-memory=100000000 --disable-usage-stats --block"]
    environment:
      HYBRID_IMPULSE_BUFFER_URL: ${HYBRID_IMPULSE_BUFFER_URL:-}
    healthcheck:
      test: ["CMD", "ray", "status", "--address=head:6379"]
      interval: 30s
      timeout: 10s
      retries: 3
    stop_grace_period: 20s

volumes:
  hybrid-impulse-data:
