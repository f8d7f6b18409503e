# GPU variant: reserves one NVIDIA device for the cloud (needs the NVIDIA container toolkit):
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up --build
# The image's torch must be a CUDA build to use it (the Dockerfile's default PyPI torch is; the
# TORCH_INDEX_URL build argument can pick the CPU build instead).
services:
  cloud:
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
