# clutterscope configuration of a real cell spread over several hosts.
#
# The same file goes to every host as /etc/clutterscope/cell.yaml:
#   router host:  clutterscope router --config /etc/clutterscope/zenoh-router.json5
#   daemon host:  clutterscope daemon --config /etc/clutterscope/cell.yaml
#   driver hosts: clutterscope driver serve KIND --config /etc/clutterscope/cell.yaml
# The daemon uses `zenoh:`; each driver node uses `node_zenoh:` with its kind's `drivers:`
# entry and that entry's `identity`. Passwords come from the environment (systemd
# EnvironmentFile; deploy/README.md).

cell: cell-1

# The daemon's session: a client of the cell's router, over TLS, as user `daemon`.
zenoh:
  mode: client
  connect: ["tls/cell-router.local:7448"]
  multicast_scouting: false
  # Relative to this file's folder: /etc/clutterscope/zenoh-client.json5 (the CA to trust).
  config_file: zenoh-client.json5
  user: daemon
  password_env: CLUTTERSCOPE_DAEMON_PASSWORD      # set by /etc/clutterscope/daemon.env

# Every remote driver node's session: a client of the same router. No user here: each node
# logs in as itself (drivers.<kind>.identity below), so that the router's access control
# lets the arm's node, and only it, serve the arm's keys.
node_zenoh:
  mode: client
  connect: ["tls/cell-router.local:7448"]
  multicast_scouting: false
  config_file: zenoh-client.json5

# Each driver runs in its own process on the host wired to its device. backend names a
# driver plugin (`clutterscope plugins` lists what is installed) and params go to its
# constructor. Only the mock backends ship with clutterscope; a real cell names its
# hardware's plugins here, e.g. `arm: {backend: ur, node: remote, params: {host: 10.0.0.2}}`.
# identity: the node's own Zenoh user (deploy/zenoh-router.json5 has one per kind); its
# password comes from /etc/clutterscope/driver-<kind>.env on the node's host.
drivers:
  lamp:
    {backend: mock, node: remote, params: {},
     identity: {user: driver-lamp, password_env: CLUTTERSCOPE_DRIVER_LAMP_PASSWORD}}
  rail:
    {backend: mock, node: remote, params: {},
     identity: {user: driver-rail, password_env: CLUTTERSCOPE_DRIVER_RAIL_PASSWORD}}
  pushbroom:
    {backend: mock, node: remote, params: {},
     identity: {user: driver-pushbroom, password_env: CLUTTERSCOPE_DRIVER_PUSHBROOM_PASSWORD}}
  tof:
    {backend: mock, node: remote, params: {},
     identity: {user: driver-tof, password_env: CLUTTERSCOPE_DRIVER_TOF_PASSWORD}}
  arm:
    {backend: mock, node: remote, params: {},
     identity: {user: driver-arm, password_env: CLUTTERSCOPE_DRIVER_ARM_PASSWORD}}

# Used by mock backends only; each remote mock node simulates a cell of its own.
simulation:
  scenario: lemons-bags
  seed: 0
  time_scale: 1.0

cycle:
  detector: kmeans-ae
  planner: radial-push
  pushes: 3
  targets: 6
  passes: 3
  registration: homography
  rescan: full
  reference_lines: 100

safety:
  clearance: 0.02
  push_height: 0.01
  link_clearance: 0.05

run_store:
  path: /var/lib/clutterscope/runs

lamp_policy: off_on_fault

timeouts:
  request: 2.0
  stop: 2.0
  liveliness_grace: 3.0           # links off the host: allow for a lost packet or two
  stage: 900.0
