# A run across containers: the broker embeds the Zenoh router; the two participants connect
# to it by service name and link to each other directly (peer to peer) on their own ports.
#   docker compose up --build        (results in ./runs/compose/results.h5)
# CASE, FIRST_NODE/FIRST and SECOND_NODE/SECOND choose the case and its participants; the
# defaults run the partitioned oscillator, whose first participant plays the fluid's role.
services:
  broker:
    build: .
    image: cosim-fsi
    command: ["cosim", "broker", "${CASE:-cases/oscillator.toml}", "--out", "/runs/compose", "--run-id", "compose", "--listen", "tcp/0.0.0.0:7447"]
    volumes:
      - ./runs:/runs
    ports:
      - "7447:7447"
  fluid:
    image: cosim-fsi
    depends_on: [broker]
    command: ["cosim", "${FIRST_NODE:-oscillator}", "--name", "${FIRST:-mass1}", "--run-id", "compose", "--connect", "tcp/broker:7447", "--listen", "tcp/0.0.0.0:7448"]
  structure:
    image: cosim-fsi
    depends_on: [broker]
    command: ["cosim", "${SECOND_NODE:-structure}", "--name", "${SECOND:-mass2}", "--run-id", "compose", "--connect", "tcp/broker:7447", "--listen", "tcp/0.0.0.0:7449"]
