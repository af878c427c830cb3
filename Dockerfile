# One image for every service of a run: broker, fluid and structure.
FROM python:3.11-slim
WORKDIR /cosim
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY broker broker
COPY fluid_node fluid_node
COPY structure_node structure_node
COPY oscillator_node oscillator_node
COPY load_node load_node
COPY cases cases
RUN pip install --no-cache-dir .
ENV PYTHONUNBUFFERED=1 NUMBA_CACHE_DIR=/tmp/numba-cache
