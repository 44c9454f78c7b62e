# On the operator's laptop: the gateway (web UI) and recording. The laptop's own router is its one
# link to the robot: set `router.zenoh.connect` to the robot's address on the field network. The
# gateway and the operator CLI (`wayfast goal|estop --profile laptop`) are clients of that router,
# so they also reach each other (Zenoh routes nothing between peers that meet only in a router).
robot: wf1
clock: sim
zenoh:
  mode: client
  connect: ["tcp/127.0.0.1:7450"]
services: [router, gateway]
router:
  zenoh:
    mode: router
    listen: ["tcp/127.0.0.1:7450"]   # not 7447: a robot profile may run on the same machine
    connect: ["tcp/127.0.0.1:7447"]  # the robot's router
    config_file: field-link.json5    # deploy/zenoh: fast loss detection, reconnect forever
gateway:
  host: 127.0.0.1        # 0.0.0.0 to serve other machines
  port: 8080
  subscribe_rgbd: false  # across the field link: the robot's small operator/image, not full frames and maps
  record_keys: [state, plan, "goal/**", estop, estop/state, "operator/**", "diagnostics/**", "health/**"]
# The online learner can run here rather than on the robot (`wayfast up --profile laptop --only
# router,gateway,learner`): it labels the small frames perception sends at the label rate while it
# subscribes (`sensors/rgbd/compressed`), and pushes its models back as patches (`wayfast bench link`).
learner:
  frames: compressed
  model: default  # what the robot's perception serves at start: the learner's patches apply to it
  buffer_dir: ~/.local/share/wayfast/learner
