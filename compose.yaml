# dyad across machines: a zenohd router and one service per role, each the `dyad`
# binary built by the Dockerfile, each with its config from config/compose/. On one
# machine, `cargo run --release -- demo` does the same without a router.
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./config/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"

  coordinator:
    build: .
    image: dyad
    command: ["dyad", "coordinator", "--config", "config/compose/coordinator.toml"]
    depends_on: [router]

  agent-left:
    image: dyad
    command: ["dyad", "agent", "--config", "config/compose/agent-left.toml"]
    depends_on: [router, coordinator]

  agent-right:
    image: dyad
    command: ["dyad", "agent", "--config", "config/compose/agent-right.toml"]
    depends_on: [router, coordinator]

  sim:
    image: dyad
    command: ["dyad", "sim", "--config", "config/compose/sim.toml"]
    depends_on: [router, agent-left, agent-right]
