# accelbridge: one image for the bridge and the simulator (docker-compose.yml runs both).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY bridge bridge
COPY device_sim device_sim
COPY config config
RUN pip install --no-cache-dir . && useradd --system --home /app accelbridge && mkdir -p /state && chown accelbridge /state
USER accelbridge
ENTRYPOINT ["accelbridge"]
CMD ["--help"]
