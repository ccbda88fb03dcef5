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
# The Franka driver's franky (and franky-sim) only in the franka image (FRANKA=true; compose's
# franka profile builds it as handover-franka).
ARG FRANKA=false
# foxglove-sdk (about 55 MB), the ROS 2 bridge's Foxglove server, only in the bridge's image
# (ROS_BRIDGE=true; compose's ros profile builds it as handover-ros). Without it the bridge still
# publishes ROS 2 topics; only ros_bridge.foxglove_port needs it.
ARG ROS_BRIDGE=false

# NUMBA_CACHE_DIR: the planner's compiled sphere kernel (numba) caches its machine code, and the
# installed package's own folder is on the read-only root; /tmp is the one writable place. It
# is a tmpfs, so each container start compiles once (a few seconds, during the planner's setup,
# before it reports alive); processes after that in the same container load the cache.
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /app
COPY pyproject.toml setup.py README.md ./
COPY handover ./handover
COPY shared ./shared
COPY services ./services
COPY models ./models
COPY data ./data
RUN extras=""; \
    case "$TELEMETRY" in \
      true) extras="telemetry" ;; \
      false) ;; \
      *) echo "TELEMETRY must be true or false, not '$TELEMETRY'" >&2; exit 1 ;; \
    esac; \
    case "${FRANKA:-false}" in \
      true) extras="${extras:+$extras,}franka" ;; \
      false) ;; \
      *) echo "FRANKA must be true or false, not '$FRANKA'" >&2; exit 1 ;; \
    esac; \
    case "${ROS_BRIDGE:-false}" in \
      true) extras="${extras:+$extras,}ros_bridge" ;; \
      false) ;; \
      *) echo "ROS_BRIDGE must be true or false, not '$ROS_BRIDGE'" >&2; exit 1 ;; \
    esac; \
    pip install ."${extras:+[$extras]}"

# The services run as this user, never as root. Containers run with a read-only root; the one
# state a service keeps, the panel's trial ledger and token, goes to /var/lib/handover (a
# volume in compose: a fresh volume takes this folder's owner).
RUN useradd --create-home --uid 1000 handover \
    && install -d -o handover -g handover -m 700 /var/lib/handover
USER handover

# Overridden per service in compose.yaml; alone, the image shows the CLI's help.
CMD ["handover", "--help"]
