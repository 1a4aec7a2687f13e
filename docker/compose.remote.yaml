# Two sites and a router: teleoperation across sites over Zenoh.
#
# On the router's machine:   docker compose -f docker/compose.remote.yaml up --build router
# On the robot's machine:    ROUTER=tcp/ROUTER_HOST:7447 NXT=usb docker compose -f docker/compose.remote.yaml up --build robot
# On the operator's machine: ROUTER=tcp/ROUTER_HOST:7447 FALCON=usb docker compose -f docker/compose.remote.yaml up --build operator
#
# Each service reads its own settings file beside this one (mounted read-only in
# /etc/fuzzyforce): router.toml, robot.toml, operator.toml. Their [zenoh] table holds
# the site's user and password; the router's also names the dictionary of accepted
# credentials (credentials.txt). Off loopback the sites refuse to start without
# credentials. Change the example passwords in all four files before use. The
# user/password check authenticates but does not encrypt: across the internet, put the
# router behind a VPN or use tls/ endpoints.
#
# Real devices: NXT=usb / FALCON=usb pick them, and the USB bus must reach the
# container (the "devices" lines below, commented out; the default is the simulator).
x-image: &image
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: fuzzyforce:latest
  restart: unless-stopped

services:
  router:
    <<: *image
    command: ["fuzzyforce", "router", "--listen", "tcp/0.0.0.0:7447",
              "--config", "/etc/fuzzyforce/router.toml"]
    ports:
      - "7447:7447"
    volumes:
      - ./router.toml:/etc/fuzzyforce/router.toml:ro
      - ./credentials.txt:/etc/fuzzyforce/credentials.txt:ro

  robot:
    <<: *image
    # The arm: --nxt usb (a real NXT; pass the USB device through) or sim.
    command: ["fuzzyforce", "serve", "--role", "robot", "--config", "/etc/fuzzyforce/robot.toml",
              "--zenoh", "${ROUTER:-tcp/router:7447}", "--nxt", "${NXT:-sim}"]
    volumes:
      - ./robot.toml:/etc/fuzzyforce/robot.toml:ro
    # devices:
    #   - /dev/bus/usb:/dev/bus/usb

  operator:
    <<: *image
    command: ["fuzzyforce", "serve", "--role", "operator", "--config", "/etc/fuzzyforce/operator.toml",
              "--zenoh", "${ROUTER:-tcp/router:7447}", "--falcon", "${FALCON:-sim}",
              "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      FUZZYFORCE_TOKEN: "${FUZZYFORCE_TOKEN:-}"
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
    volumes:
      - ./operator.toml:/etc/fuzzyforce/operator.toml:ro
    # devices:
    #   - /dev/bus/usb:/dev/bus/usb
