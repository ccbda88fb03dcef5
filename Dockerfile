# One image for every handover service; compose picks the process with `command`.
# The services run on onnxruntime and need no torch: the image installs no `train` extra. It
# copies no world/: no deployed service imports the simulator (tests/test_layout.py), and
# setup.py leaves an absent folder out of the install. .dockerignore keeps the build context to
# the folders copied here.

# The base image. A tag moves; pass a digest to build from exactly one image, e.g.
#   docker compose build --build-arg PYTHON_IMAGE=python:3.11-slim@sha256:<digest>
# (compose passes $PYTHON_IMAGE through; `docker buildx imagetools inspect python:3.11-slim`
# prints the tag's current digest).
ARG PYTHON_IMAGE=python:3.11-slim
FROM ${PYTHON_IMAGE}

# rerun (telemetry) is about 660 MB and off unless HANDOVER_TELEMETRY__SINK is set: installed
# only when asked (TELEMETRY=true; compose: WITH_TELEMETRY=true). Without it no process imports
# rerun (handover.shared.telemetry imports it only for an enabled sink).
ARG TELEMETRY=false

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1

WORKDIR /app
COPY pyproject.toml setup.py README.md ./
COPY handover ./handover
COPY shared ./shared
COPY services ./services
COPY models ./models
COPY data ./data
RUN case "$TELEMETRY" in \
      true) pip install ".[telemetry]" ;; \
      false) pip install . ;; \
      *) echo "TELEMETRY must be true or false, not '$TELEMETRY'" >&2; exit 1 ;; \
    esac

# The services run as this user, never as root. Containers run with a read-only root; the one
# state a service keeps, the panel's trial ledger and token, goes to /var/lib/handover (a
# volume in compose: a fresh volume takes this folder's owner).
RUN useradd --create-home --uid 1000 handover \
    && install -d -o handover -g handover -m 700 /var/lib/handover
USER handover

# Overridden per service in compose.yaml; alone, the image shows the CLI's help.
CMD ["handover", "--help"]
