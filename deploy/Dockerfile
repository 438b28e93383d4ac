# One image for every etdeepc service; the container's command picks it:
#   docker run etdeepc:0.1.0 services.solver --zenoh-config /etc/etdeepc/zenoh/client.json5
# Build from the repository root: docker build -f deploy/Dockerfile -t etdeepc:0.1.0 .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY deploy/constraints.txt ./deploy/
COPY shared ./shared
COPY services ./services
# CPU wheels of torch: the trigger networks are tiny and the image stays a fraction of the CUDA size.
# The constraints hold every package at the version the tests ran against.
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu -c deploy/constraints.txt . \
    && useradd --create-home --uid 1000 etdeepc \
    && mkdir -p /data/runs && chown -R etdeepc /data

COPY deploy/zenoh /etc/etdeepc/zenoh
USER etdeepc
WORKDIR /data
ENTRYPOINT ["python", "-m"]
CMD ["services.router", "--help"]
