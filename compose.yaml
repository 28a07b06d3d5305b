# dyad across machines: Zenoh's router and one service per role, each the `dyad` binary
# built by the Dockerfile, each with its config from config/compose/. Every link is mutual
# TLS over QUIC (UDP 7447) and the router enforces the team's access control
# (config/zenoh/router.json5); the services are its clients and take only what it
# forwards. The first `docker compose up` makes the team's credentials in the `certs`
# volume (`dyad certs init`); the observer's (read-only) is there too:
#   docker compose cp coordinator:/etc/dyad/certs ./certs
# On one machine, `cargo run --release -- demo` (peers) or `… demo --router` does the same
# without Docker.
services:
  certs:
    build: .
    image: dyad
    # Once: a later `up` finds the roster and keeps the credentials.
    command: ["sh", "-c", "test -f /etc/dyad/certs/roster.json || dyad certs init /etc/dyad/certs --router router --listen 0.0.0.0 --san router --paths-as /etc/dyad/certs"]
    volumes:
      - certs:/etc/dyad/certs

  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./config/zenoh/router.json5:/etc/zenoh/router.json5:ro
      - certs:/etc/dyad/certs:ro
    ports:
      - "7447:7447/udp"
    depends_on:
      certs: { condition: service_completed_successfully }

  coordinator:
    image: dyad
    command: ["dyad", "coordinator", "--config", "config/compose/coordinator.toml"]
    volumes:
      - certs:/etc/dyad/certs:ro
    depends_on: [router]

  # The simulator serves each arm over libfranka's protocol (FCI) on a point-to-point
  # network of its own, as a Franka's control box on its cable; the team's traffic goes
  # through the router, the robot link never does (docs/deployment.md §Robot link).
  sim:
    image: dyad
    command: ["dyad", "sim", "--config", "config/compose/sim.toml"]
    # SCHED_FIFO for the stepping thread, as an arm's controller has (without it: warned,
    # ordinary; docs/decisions.md §Real-time priority).
    cap_add: [SYS_NICE]
    volumes:
      - certs:/etc/dyad/certs:ro
    networks:
      default: {}
      robot-left: { ipv4_address: 10.48.1.2 }
      robot-right: { ipv4_address: 10.48.2.2 }
    depends_on: [router, coordinator]

  agent-left:
    image: dyad
    command: ["dyad", "agent", "--config", "config/compose/agent-left.toml"]
    # SCHED_FIFO for the control loop, as franka-rs asks for it.
    cap_add: [SYS_NICE]
    volumes:
      - certs:/etc/dyad/certs:ro
    networks:
      default: {}
      robot-left: { ipv4_address: 10.48.1.3 }
    # Its robot may not listen yet (a refused connection ends the agent, exit 2).
    restart: on-failure
    depends_on: [router, coordinator, sim]

  agent-right:
    image: dyad
    command: ["dyad", "agent", "--config", "config/compose/agent-right.toml"]
    # SCHED_FIFO for the control loop, as franka-rs asks for it.
    cap_add: [SYS_NICE]
    volumes:
      - certs:/etc/dyad/certs:ro
    networks:
      default: {}
      robot-right: { ipv4_address: 10.48.2.3 }
    restart: on-failure
    depends_on: [router, coordinator, sim]

networks:
  default: {}
  robot-left:
    internal: true
    ipam:
      config: [{ subnet: 10.48.1.0/29 }]
  robot-right:
    internal: true
    ipam:
      config: [{ subnet: 10.48.2.0/29 }]

volumes:
  certs:
