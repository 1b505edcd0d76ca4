# accelbridge: one image for the bridge and the simulator (docker-compose.yml runs both).
# The build stage has a C compiler: setup.py compiles the estimator (bridge/pipeline/estimator.py,
# with Cython) and CI=1 makes that build required, so an image never ships the slower
# interpreted estimator by accident. The runtime stage installs the wheels it made, with no index:
# the project's and its dependencies', with the extras `make demo` installs ([web]: the live page,
# which bridge.compose.toml turns on; [foxglove]: the Foxglove server and MCAP output).
FROM python:3.11-slim AS build
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY protocol protocol
COPY bridge bridge
COPY device_sim device_sim
COPY accelbridge accelbridge
RUN CI=1 pip wheel --no-cache-dir --wheel-dir /wheels '.[web,foxglove]'

FROM python:3.11-slim
WORKDIR /app
COPY --from=build /wheels /wheels
COPY config/bridge.compose.toml config/
RUN pip install --no-cache-dir --no-index --find-links /wheels 'accelbridge[web,foxglove]' && rm -rf /wheels \
    && useradd --system --home /app accelbridge && mkdir -p /state && chown accelbridge /state
USER accelbridge
ENTRYPOINT ["accelbridge"]
CMD ["--help"]
