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
# The trigger networks are tiny, so torch's CPU build is all the image needs, a fraction of the CUDA
# build's size. Give the address of an index that serves torch's CPU wheels (PyTorch publishes one)
# as --build-arg TORCH_INDEX_URL=... (compose passes the variable of that name on); without it pip
# takes torch from the default index, which on Linux x86-64 is the CUDA build.
# The constraints hold every package at the version the tests ran against.
ARG TORCH_INDEX_URL=
RUN if [ -z "$TORCH_INDEX_URL" ]; then echo "warning: TORCH_INDEX_URL is not set: torch comes from the" \
        "default index (on Linux x86-64 the CUDA build, several GB)" >&2; fi \
    && pip install ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} -c deploy/constraints.txt . \
    && useradd --create-home --uid 1000 etdeepc \
    && mkdir -p /data/runs && chown -R etdeepc /data

COPY deploy/zenoh /etc/etdeepc/zenoh
USER etdeepc
WORKDIR /data
ENTRYPOINT ["python", "-m"]
CMD ["services.router", "--help"]
