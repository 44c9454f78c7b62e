# On the robot (the Jetson): estimation, perception and control stay here, next to the sensors.
# The sim stands in for the hardware driver until a real driver replaces it (then `clock: wall`).
# The router listens on every interface so the laptop can connect across the field network.
robot: wf1
clock: sim
zenoh:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
services: [router, sim, estimator, perception, controller]
router:
  zenoh: {mode: router, listen: ["tcp/0.0.0.0:7447"], connect: []}
# The online learner (services/learner/node.py) is not started by default: `wayfast up --profile robot
# --only router,...,learner` adds it. It runs where the camera is, so frames never cross the field link.
learner:
  model: default  # what perception starts with; the learner fine-tunes from it and from what it pushes
  buffer_dir: ~/.local/share/wayfast/learner
