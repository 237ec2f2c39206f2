# pide nodes (plant, controller, recorder, router) in one image; docker-compose.yml picks the command.
# The runtime needs no torch: every backend's inference runs on NumPy or ONNX Runtime. For training inside a
# container, build with --build-arg EXTRAS=train (torch's CPU build comes from PyTorch's CPU index below).
# Where python:3.11-slim cannot be pulled (no registry), .ci/compose_stack.sh makes a local image of that name
# from Debian bookworm's python3 (3.11) with mmdebstrap (deploy/README.md).
FROM python:3.11-slim

ARG EXTRAS=""
ENV PYTHONUNBUFFERED=1 OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 MPLCONFIGDIR=/tmp/matplotlib
WORKDIR /app

COPY pyproject.toml ./
# the dependencies first, in their own layer: a change of the sources alone does not download them again
RUN python -c "import subprocess, sys, tomllib; \
deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
subprocess.check_call([sys.executable, '-m', 'pip', 'install', *deps])"
COPY README.md ./
COPY pide ./pide
COPY services ./services
COPY plant_sim ./plant_sim
COPY controller ./controller
COPY recorder ./recorder
COPY training ./training
COPY pide_cli ./pide_cli
# the compiled hot path's shared header: the C modules build where the image has a compiler; without one the install
# goes on and the nodes run the Python references (docs/BENCHMARKS.md, "The compiled hot path")
COPY native ./native
# the shipped checkpoints (controller/checkpoints/*) and the access-control policy are package data
RUN if [ -n "$EXTRAS" ]; then \
        pip install --extra-index-url https://download.pytorch.org/whl/cpu ".[$EXTRAS]"; \
    else \
        pip install .; \
    fi

# the compose routers' first step: ./runs and ./certs for the invoking user, then the router as that user
COPY deploy/compose-init.sh /usr/local/bin/pide-compose-init
RUN chmod 0755 /usr/local/bin/pide-compose-init && mkdir -p /app/runs
CMD ["pide", "--help"]
