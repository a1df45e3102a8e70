# One image for the three stations (master, co-pilot, slave); the router is eclipse/zenoh.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    TELEOP_MODELS_DIR=/app/models

WORKDIR /app
COPY pyproject.toml README.md ./
COPY common ./common
COPY master_station ./master_station
COPY copilot_station ./copilot_station
COPY slave_station ./slave_station
COPY teleop ./teleop
COPY scenarios ./scenarios
COPY models ./models
COPY deploy ./deploy

# The CPU build of torch (the default PyPI wheel is the multi-GB CUDA build).
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
 && pip install .

ARG GIT_SHA=unknown
ENV TELEOP_GIT_SHA=${GIT_SHA}

# Each service runs one station: `python -m master_station --scenario ...` (see docker-compose.yml).
CMD ["python", "-m", "teleop.cli", "--help"]
