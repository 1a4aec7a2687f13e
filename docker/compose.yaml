# docker compose -f docker/compose.yaml up --build
services:
  console:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: fuzzyforce:latest
    ports:
      - "127.0.0.1:8000:8000"
    # Published on the host's loopback only: the console has no authentication
    # yet, so do not publish it on other interfaces.
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/info', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
