# A ROS 2 robot (rmw_zenoh: RMW_IMPLEMENTATION=rmw_zenoh_cpp on the robot) drives the stack, with no
# sim and no bridge process of ROS's own. Our router on tcp/0.0.0.0:7447 is where the robot's ROS 2
# nodes connect, as they would to `ros2 run rmw_zenoh_cpp rmw_zenohd` (do not run both on one
# port; to keep rmw_zenohd, drop `router` from services). The laptop connects to it too.
# Header stamps are the clock: `clock: wall`, with the robot's computer NTP-synced.
# Topic names and types are ros2.topics (common/ros2/topics.py lists them with their defaults).
robot: wf1
clock: wall
zenoh:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
services: [router, ros2, estimator, perception, controller]
router:
  zenoh: {mode: router, listen: ["tcp/0.0.0.0:7447"], connect: []}
ros2:
  domain_id: 0  # the robot's ROS_DOMAIN_ID
  distro: jazzy  # humble: rmw_zenoh's placeholder type hash
  # datum: {lat: 40.0656, lon: -88.2086, alt: 220.0}  # the ENU origin; unset: the first good fix
  topics:
    gnss: /gnss/fix
    imu: /imu/data
    color: /camera/color/image_raw
    color_type: sensor_msgs/msg/Image
    depth: /camera/aligned_depth_to_color/image_raw
    camera_info: /camera/color/camera_info
    cmd_vel: /cmd_vel
    cmd_vel_type: geometry_msgs/msg/Twist
perception:
  model: default
  device: auto
