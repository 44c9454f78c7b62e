# The simulator plays a ROS 2 robot: its sensors and base speak only ROS 2 topics over rmw_zenoh
# (sim.ros2), and the stack reaches it only through the ros2 bridge, exactly as it would a real
# ROS 2 robot under robot-ros2. The robot runs on sim time: it publishes /clock, which the bridge
# follows as our `clock`.
robot: wf1
clock: sim
zenoh:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
services: [router, sim, ros2, estimator, perception, controller, gateway]
router:
  zenoh: {mode: router, listen: ["tcp/127.0.0.1:7447"], connect: []}
sim:
  scenario: mixed
  seed: 0
  realtime_factor: 1.0
  ros2: {enabled: true, stamp: sim}
ros2:
  follow_clock: true
  datum: {lat: 40.0656, lon: -88.2086, alt: 220.0}  # the sim's ENU origin (sim.ros2.datum), so goals are in its frame
  topics: {joint_states: /joint_states}
gateway:
  host: 127.0.0.1
  port: 8080
perception:
  model: default
  device: auto
