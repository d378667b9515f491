# One-shot reproduction of the paper example:
#   docker build -t mmctl . && docker run --rm -v "$PWD/runs:/app/runs" mmctl
# The run directory (config.yaml, traces.h5, summary.json, fig1-4.png) appears in ./runs.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    MPLCONFIGDIR=/tmp/matplotlib

RUN useradd --create-home --uid 1000 mmctl
WORKDIR /app
COPY requirements.lock pyproject.toml README.md ./
COPY mmctl ./mmctl
COPY configs ./configs

# install (the same line runs in CI, in a fresh virtual environment)
RUN python -m pip install --no-cache-dir -r requirements.lock && python -m pip install --no-cache-dir --no-deps .

RUN mkdir -p /app/runs && chown mmctl:mmctl /app/runs
USER mmctl

# default command (the same line runs in CI after the install above)
CMD ["mmctl", "run", "configs/four_tank.yaml"]
