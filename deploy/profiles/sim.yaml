# The whole stack on one machine in the MuJoCo simulation (the default without a robot).
robot: wf1
clock: sim
zenoh:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
services: [router, sim, estimator, perception, controller, gateway]
router:
  zenoh: {mode: router, listen: ["tcp/127.0.0.1:7447"], connect: []}
sim:
  scenario: mixed
  seed: 0
  realtime_factor: 1.0
gateway:
  host: 127.0.0.1
  port: 8080
perception:
  model: default  # the shipped TravNet (common/traversability/weights); geometric if it is missing
  device: auto
# Threads, cores and nice level of each service come from common.cpu.DEFAULTS by this machine's core
# count; a section's `cpu: {threads: 2, cores: [1], nice: 5}` overrides them.
# The online learner (services/learner/node.py) is not started by default: `wayfast up --profile sim
# --only router,...,learner` adds it. It runs where the camera is, so frames never cross the field link.
learner:
  model: default  # what perception starts with; the learner fine-tunes from it and from what it pushes
  buffer_dir: ~/.local/share/wayfast/learner
