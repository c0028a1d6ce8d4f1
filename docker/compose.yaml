# docker compose -f docker/compose.yaml up --build
#
# The service on http://127.0.0.1:8000 (the host's loopback only), its buffer and models in the
# named volume `hybrid-impulse-data`, which outlives the container. Put the CPU torch 2.13.0
# wheel in docker/wheels/ first (see docker/wheels/README.md), or point TORCH_WHEELS elsewhere
# inside the repository.
services:
  hybrid-impulse:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        TORCH_WHEELS: ${TORCH_WHEELS:-docker/wheels}
    image: hybrid-impulse:0.1.0
    init: true  # reaps the retraining worker processes; forwards SIGTERM to the server
    ports:
      - "127.0.0.1:${HYBRID_IMPULSE_HOST_PORT:-8000}:8000"
    volumes:
      - hybrid-impulse-data:/data
    environment:
      # Set it to require `Authorization: Bearer <token>` on the learner's train and activate routes.
      HYBRID_IMPULSE_LEARNER_TOKEN: ${HYBRID_IMPULSE_LEARNER_TOKEN:-}
      HYBRID_IMPULSE_MAX_WORLDS: ${HYBRID_IMPULSE_MAX_WORLDS:-256}
    restart: unless-stopped
    stop_grace_period: 20s

volumes:
  hybrid-impulse-data:
