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
    # The image runs as an unprivileged user, so capabilities would not reach it; these
    # limits let that user give the control loop real-time priority (SCHED_FIFO up to
    # 20, Settings.loop_realtime = 10) and a lower nice value (down to -10). Without
    # them the loop runs at normal priority and says so in its state.
    ulimits:
      rtprio: 20
      nice: 30
    # The loop also asks the kernel to keep idle CPUs awake (Settings.loop_cpu_latency_us,
    # through /dev/cpu_dma_latency). The device is root's alone unless a host udev rule
    # opens it to a group, e.g. KERNEL=="cpu_dma_latency", GROUP="realtime", MODE="0660";
    # then pass it in and add that group's id (without it the loop says the request was
    # refused and runs as before):
    # devices:
    #   - /dev/cpu_dma_latency
    # group_add:
    #   - "GID_OF_REALTIME_ON_THE_HOST"
    restart: unless-stopped
    # /healthz needs no token (every other route does on 0.0.0.0) and answers only "ok"
    # (200) or "faulted" (503: the loop faulted or stopped; POST /api/reset clears it).
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
