# One-shot reproduction of the paper example (the README's line; scripts/docker_e2e.sh runs it):
#   docker build -t mmctl --build-arg GIT_COMMIT="$(git rev-parse HEAD)" . && mkdir -p runs && docker run --rm --user "$(id -u):$(id -g)" -v "$PWD/runs:/app/runs" mmctl
# The run directory (config.yaml, traces.h5, summary.json, fig1-4.png) appears in ./runs,
# owned by the user who ran the line.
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

# install (CI builds this image; where no engine can run, .ci/run runs this line in a venv)
RUN python -m pip install --no-cache-dir -r requirements.lock && python -m pip install --no-cache-dir --no-deps .

# the commit the image is built from (.dockerignore drops .git), read into the runs' provenance
ARG GIT_COMMIT=
ENV MMCTL_GIT_COMMIT=$GIT_COMMIT
LABEL org.opencontainers.image.revision=$GIT_COMMIT

RUN mkdir -p /app/runs && chown mmctl:mmctl /app/runs
USER mmctl

# default command (likewise run by .ci/run's venv stand-in after the install above)
CMD ["mmctl", "run", "configs/four_tank.yaml"]
