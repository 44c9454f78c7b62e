"""The ROS 2 robot's driver: its topics over rmw_zenoh <-> our keys (DESIGN.md, "ROS 2 robots")."""
