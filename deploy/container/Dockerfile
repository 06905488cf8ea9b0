# The navistar image: every role (train, actor, replay, learner, reward-model, teacher, label) is a
# `navistar` subcommand. Build from the repository root:
#   docker build -f deploy/container/Dockerfile -t navistar:0.1.0 .
# The install mirrors scripts/install.sh: versions pinned by constraints.txt (torch's CPU build; for a GPU
# learner build with --build-arg TORCH_INDEX=<a CUDA wheel index>), pyrvo without its unneeded ir-sim.
FROM python:3.11-slim

# openssl: `navistar train` makes the run's TLS certificates when it was not given them.
RUN apt-get update && apt-get install -y --no-install-recommends openssl \
    && rm -rf /var/lib/apt/lists/*

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
WORKDIR /opt/navistar
COPY pyproject.toml setup.py constraints.txt README.md ./
COPY navistar ./navistar
COPY crowd_env ./crowd_env
COPY learner ./learner
COPY actors ./actors
COPY reward_model ./reward_model
COPY replay ./replay
COPY protocol ./protocol
COPY deploy ./deploy
COPY networks ./networks
COPY runtime ./runtime
# gcc only while installing: it compiles the codec's fast path (protocol/_fastcodec.c; without it the codec
# runs its pure-Python path, 2-4x slower per message), then goes.
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install --no-cache-dir --index-url "$TORCH_INDEX" torch==2.13.0 \
    && pip install --no-cache-dir -c constraints.txt . \
    && pip install --no-cache-dir -c constraints.txt --no-deps pyrvo==0.4.3 \
    && python -c "import protocol._fastcodec" \
    && apt-get purge -y gcc libc6-dev && apt-get autoremove -y && rm -rf /var/lib/apt/lists/*

# Roles keep nothing in the image (the run folder is a volume: deploy/k8s/navistar.yaml) and run as a
# user without privileges; the manifests give that uid the volume through fsGroup.
RUN useradd --uid 10001 --create-home navistar
USER 10001
ENV PYTHONUNBUFFERED=1
ENTRYPOINT []
CMD ["navistar", "--help"]
