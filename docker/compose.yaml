# docker compose -f docker/compose.yaml up --build
services:
  console:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: fuzzyforce:latest
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      # Leave unset to have a token generated and printed at start (docker logs).
      FUZZYFORCE_TOKEN: "${FUZZYFORCE_TOKEN:-}"
    # Lets the control loop take real-time priority (Settings.loop_realtime); without
    # it the loop runs at normal priority and says so in its state.
    cap_add:
      - SYS_NICE
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/info', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
