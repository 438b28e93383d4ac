# Deployment of the distributed system: a Zenoh router and one container per service, all from
# one image (deploy/Dockerfile). Pick the set-up with a profile:
#
#   docker compose --profile sim up -d      # digital twin: plant and mocap simulated, one episode on start
#   docker compose --profile hw up -d       # real arm: serial bridge and OptiTrack reader on this host
#                                           # (ETDEEPC_NATNET_SERVER: the Motive PC; docs/hardware.md)
#   docker compose logs -f agent
#   docker compose down                     # the recorder gets SIGTERM and finishes its MCAP file
#
# Recordings and training runs land in ./runs: create it first, writable by uid 1000 (the services'
# user: `mkdir runs && sudo chown 1000 runs`); compose refuses to start without it. The router is
# published on this host only: ETDEEPC_PUBLISH_ADDRESS=0.0.0.0 lets a solver on another machine in,
# and with it anyone on that network (the router has no access control, and in the hw profile a
# plant/command moves the arm). One interface's address opens that interface alone, but then not
# loopback, which the hw profile's mocap (on the host's network) connects to. Every service connects to the
# router as a client (deploy/zenoh/client.json5); multicast scouting is off everywhere. Build with
# TORCH_INDEX_URL set to an index of torch's CPU wheels (see deploy/Dockerfile). See
# docs/distributed.md.
name: etdeepc

x-service: &service
  image: etdeepc:0.1.0
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:  # an index serving torch's CPU wheels; unset, the image gets the default index's CUDA build
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
  restart: unless-stopped
  init: true
  depends_on:
    router:
      condition: service_healthy
  volumes:
    - type: bind
      source: ./runs
      target: /data/runs
      bind:
        create_host_path: false  # one Docker would create belongs to root: the services could not write

x-health: &health
  interval: 10s
  timeout: 5s
  retries: 3
  start_period: 60s

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    init: true
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "${ETDEEPC_PUBLISH_ADDRESS:-127.0.0.1}:7447:7447"
    healthcheck:
      # The REST plugin answers once the router runs; the router's admin-space entry is a query
      # that no service's queryable sees.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      <<: *health
      start_period: 10s

  recorder:
    <<: *service
    profiles: [sim, hw]
    # One new file per start: /data/runs/recording-<UTC time>.mcap (a restart never overwrites one).
    command: [services.recorder, --zenoh-config, /etc/etdeepc/zenoh/client.json5]
    stop_grace_period: 30s  # SIGTERM: drain the queue, write the summary and footer
    healthcheck:
      test: [CMD, etdeepc, alive, recorder, --zenoh-config, /etc/etdeepc/zenoh/client.json5]
      <<: *health

  solver:
    <<: *service
    profiles: [sim, hw]
    # Collects the ramp-and-hold data set on start (seed 0, ~2 s); to serve a file from `etdeepc collect`
    # instead, put it in ./runs and add ETDEEPC_SOLVER_DATASET: /data/runs/<file>.npz to this service's
    # environment (a variable of the shell that runs compose does not reach the container).
    command: [services.solver, --zenoh-config, /etc/etdeepc/zenoh/client.json5]
    healthcheck:
      test: [CMD, etdeepc, alive, solver, --zenoh-config, /etc/etdeepc/zenoh/client.json5]
      <<: *health

  agent:
    <<: *service
    profiles: [sim]
    depends_on: &after-recorder
      router:
        condition: service_healthy
      recorder:
        condition: service_healthy
    # One lockstep episode once plant, mocap, solver and recorder are alive; then it serves agent/run.
    command: [services.agent, --zenoh-config, /etc/etdeepc/zenoh/client.json5, --clock, lockstep, --autostart, "1",
              --require, plant, --require, mocap, --require, solver, --require, recorder]
    environment:
      ETDEEPC_AGENT_POLICY: periodic  # or threshold:<mm>, or /data/runs/<policy>.zip
    healthcheck: &agent-health
      test: [CMD, etdeepc, alive, agent, --zenoh-config, /etc/etdeepc/zenoh/client.json5]
      <<: *health

  trainer:
    <<: *service
    profiles: [sim]
    command: [services.trainer, --zenoh-config, /etc/etdeepc/zenoh/client.json5, --out-dir, /data/runs/training]
    healthcheck:
      test: [CMD, etdeepc, alive, trainer, --zenoh-config, /etc/etdeepc/zenoh/client.json5]
      <<: *health

  # --- simulation: the digital twin and its mocap stand-in -------------------------------------
  plant:
    <<: *service
    profiles: [sim]
    command: [services.plant, --zenoh-config, /etc/etdeepc/zenoh/client.json5, --arm, twin, --clock, lockstep]
    healthcheck:
      test: [CMD, etdeepc, alive, plant, --zenoh-config, /etc/etdeepc/zenoh/client.json5]
      <<: *health

  mocap:
    <<: *service
    profiles: [sim]
    command: [services.mocap, --zenoh-config, /etc/etdeepc/zenoh/client.json5, --source, twin]
    healthcheck:
      test: [CMD, etdeepc, alive, mocap, --zenoh-config, /etc/etdeepc/zenoh/client.json5]
      <<: *health

  # --- hardware: Arduino over USB serial, OptiTrack NatNet over UDP multicast ----------------------
  # The plant is not restarted on its own: opening the port reboots the board, which takes the pose
  # the arm stands in as its zero. After a lost link, see the arm is straight before starting it again.
  plant-hw:
    <<: *service
    profiles: [hw]
    restart: "no"
    devices:
      - /dev/ttyACM0:/dev/ttyACM0
    group_add: [dialout]  # the serial device's group on the host
    stop_grace_period: 45s  # it homes the arm as it stops: up to 34 s at the firmware's 100 steps/s
    command: [services.plant, --zenoh-config, /etc/etdeepc/zenoh/client.json5, --arm, serial,
              --serial-port, /dev/ttyACM0, --clock, wallclock, --rate-hz, "4"]
    healthcheck:
      test: [CMD, etdeepc, alive, plant, --zenoh-config, /etc/etdeepc/zenoh/client.json5]
      <<: *health

  agent-hw:
    <<: *service
    profiles: [hw]
    depends_on: *after-recorder
    # The paper's 4 Hz wall clock; episodes start on request (agent/run), never on their own.
    command: [services.agent, --zenoh-config, /etc/etdeepc/zenoh/client.json5, --clock, wallclock, --rate-hz, "4",
              --solve-deadline-s, "0.1"]
    environment:
      ETDEEPC_AGENT_POLICY: periodic
    healthcheck: *agent-health

  mocap-hw:
    <<: *service
    profiles: [hw]
    network_mode: host  # NatNet multicast does not cross Docker's bridge network
    command: [services.mocap, --mode, client, --connect, tcp/127.0.0.1:7447, --source, natnet]
    # Restarted like the others: until the Motive PC answers its version query, it exits (status 2,
    # saying why) and is started again.
    environment:  # the Motive PC (it answers the NatNet version query) and this host's address on its network
      ETDEEPC_MOCAP_NATNET_SERVER: ${ETDEEPC_NATNET_SERVER:-127.0.0.1}
      ETDEEPC_MOCAP_NATNET_INTERFACE: ${ETDEEPC_NATNET_INTERFACE:-0.0.0.0}
    healthcheck:
      test: [CMD, etdeepc, alive, mocap, --connect, tcp/127.0.0.1:7447]
      <<: *health
