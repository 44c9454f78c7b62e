# On the operator's laptop: the gateway (web UI) and recording. Set `zenoh.connect` to the
# robot's address on the field network (or pass --connect / WAYFAST_GATEWAY_ZENOH__CONNECT).
robot: wf1
clock: sim
zenoh:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
services: [gateway]
