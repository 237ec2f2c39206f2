# pide nodes (plant, controller, recorder) in one image; docker-compose.yml picks the command.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# the CPU build of torch (the learned backends); a bare "torch" would pull a multi-GB CUDA build
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0"

COPY pyproject.toml README.md* ./
COPY pide ./pide
COPY plant_sim ./plant_sim
COPY controller ./controller
COPY services ./services
COPY recorder ./recorder
# the shipped checkpoints (controller/checkpoints/*.pt) are package data
RUN pip install .

RUN mkdir -p /app/runs
CMD ["pide", "--help"]
