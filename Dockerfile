# glossplan: the planner and its API in a container.
# Every command here also works in a plain Debian (bookworm) Python 3.11 environment.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 GLOSSPLAN_DATA_DIR=/data
WORKDIR /opt/glossplan
COPY pyproject.toml README.md LICENSE ./
COPY app ./app
COPY sim ./sim
COPY static ./static
COPY cases ./cases
RUN python -m pip install --upgrade pip && python -m pip install -e .
# Warm-up: build the built-in tongue's surface and voxel mesh once (also checks the install).
RUN glossplan mesh --element-volume 16

VOLUME ["/data"]
EXPOSE 8080 8081
# Inside a container the planner must listen on all interfaces to be reachable through -p;
# outside Docker it binds 127.0.0.1 by default.
CMD ["glossplan", "serve", "--host", "0.0.0.0", "--port", "8080", "--api-port", "8081", "--data-dir", "/data"]
