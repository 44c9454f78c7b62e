# On the operator's laptop: the gateway (web UI) and recording. Set `zenoh.connect` to the
# robot's address on the field network (or pass --connect / WAYFAST_GATEWAY_ZENOH__CONNECT).
robot: wf1
clock: sim
zenoh:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
  config_file: field-link.json5  # deploy/zenoh: fast loss detection, reconnect forever
services: [gateway]
gateway:
  host: 127.0.0.1        # 0.0.0.0 to serve other machines
  port: 8080
  subscribe_rgbd: false  # across the field link: the robot's small operator/image, not full frames and maps
  record_keys: [state, plan, "goal/**", estop, operator/image, "diagnostics/**", "health/**"]
