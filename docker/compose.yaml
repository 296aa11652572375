# Primitex on one Docker host (docs/deploy.md explains each setup; run these from the repository root).
#
#   docker compose -f docker/compose.yaml up -d                       the CPU service (llvmpipe) on :8000
#   docker compose -f docker/compose.yaml --profile gpu up -d primitex-gpu
#                                                                     the GPU service on :8001, one worker per GPU
#   docker compose -f docker/compose.yaml --profile ray up -d ray-head ray-worker
#                                                                     a Ray head serving on :8002, CPU Ray workers
#   docker compose -f docker/compose.yaml --profile ray-gpu up -d ray-head ray-worker-gpu
#                                                                     the same with a GPU Ray worker (one actor per GPU)
#
# Every container mounts the same data volume at /data: the workers read the sessions' plates and rigs, and write
# their previews, by the paths the service gives them. Plates referenced under --allow-root folders must also be
# mounted at the same path in every container (add them to x-data's volumes).

name: primitex

x-cpu-image: &cpu-image
  image: primitex:cpu
  build:
    context: ..
    dockerfile: docker/Dockerfile

x-gpu-image: &gpu-image
  image: primitex:gpu
  build:
    context: ..
    dockerfile: docker/Dockerfile.gpu

x-data: &data
  volumes:
    - primitex-data:/data
  environment:
    PRIMITEX_TOKEN: ${PRIMITEX_TOKEN:-}
  restart: unless-stopped

x-all-gpus: &all-gpus
  resources:
    reservations:
      devices:
        - driver: nvidia
          count: all
          # graphics is the capability that brings the driver's EGL (NVIDIA_DRIVER_CAPABILITIES)
          capabilities: [gpu, compute, utility, graphics]

services:
  primitex:
    <<: [*cpu-image, *data]
    ports:
      - "${PRIMITEX_PORT:-8000}:8000"

  primitex-gpu:
    <<: [*gpu-image, *data]
    profiles: [gpu]
    ports:
      - "${PRIMITEX_GPU_PORT:-8001}:8000"
    deploy: *all-gpus

  # The Ray head runs the service as the cluster's driver; it solves nothing itself (no CPUs or GPUs for
  # actors), so segments go to the workers, one actor per GPU or one per CPU worker node.
  ray-head:
    <<: [*cpu-image, *data]
    profiles: [ray, ray-gpu]
    hostname: ray-head
    shm_size: 1gb
    ports:
      - "${PRIMITEX_RAY_PORT:-8002}:8000"
    command:
      - sh
      - -c
      - >-
        ray start --head --port=6379 --num-cpus=0 --num-gpus=0 --include-dashboard=false --disable-usage-stats
        && exec primitex serve --host 0.0.0.0 --port 8000 --data-dir /data --backend ray --ray-address auto

  ray-worker:
    <<: [*cpu-image, *data]
    profiles: [ray]
    shm_size: 1gb
    depends_on: [ray-head]
    deploy:
      replicas: 2
    healthcheck:
      disable: true
    command: ["ray", "start", "--address=ray-head:6379", "--num-cpus=1", "--disable-usage-stats", "--block"]

  ray-worker-gpu:
    <<: [*gpu-image, *data]
    profiles: [ray-gpu]
    shm_size: 4gb
    depends_on: [ray-head]
    deploy: *all-gpus
    healthcheck:
      disable: true
    command: ["ray", "start", "--address=ray-head:6379", "--disable-usage-stats", "--block"]

volumes:
  primitex-data:
