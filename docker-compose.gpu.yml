# GPU variant: reserves one NVIDIA device for the cloud (needs the NVIDIA container toolkit):
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up --build
# The image's torch must be a CUDA build (the Dockerfile's default PyPI torch is), and the cloud
# must be told to use it where its settings offer a device.
services:
  cloud:
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
