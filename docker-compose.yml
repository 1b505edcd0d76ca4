# mosquitto + two simulated boards (one over socketcand, one over UART-over-TCP) + the bridge.
#   docker compose up --build
#   mosquitto_sub -h 127.0.0.1 -t 'accelbridge/#' -v
#   the live page: http://127.0.0.1:8080/
# Only the broker's and the page's ports are published, and only on the host's loopback.
services:
  mosquitto:
    image: eclipse-mosquitto:2
    command: ["mosquitto", "-c", "/mosquitto-no-auth.conf"]
    ports:
      - "127.0.0.1:1883:1883"

  sim-can:
    build: .
    command: ["sim", "--transport", "socketcand", "--host", "0.0.0.0", "--port", "29536",
              "--node", "1", "--node", "2", "--scenario", "stop_and_go", "--duration", "3600", "--realtime"]
    restart: unless-stopped  # a new hour of motion after each run

  sim-uart:
    build: .
    command: ["sim", "--transport", "uart-tcp", "--host", "0.0.0.0", "--port", "5555",
              "--node", "3", "--scenario", "random_smooth", "--duration", "3600", "--realtime"]
    restart: unless-stopped  # a new hour of motion after each run

  bridge:
    build: .
    command: ["run", "--config", "/app/config/bridge.compose.toml"]
    depends_on: [mosquitto, sim-can, sim-uart]
    ports:
      - "127.0.0.1:8080:8080"  # the live page ([web] in config/bridge.compose.toml)
    volumes:
      - bridge-state:/state
    restart: unless-stopped

volumes:
  bridge-state:
