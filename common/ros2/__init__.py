"""ROS 2 support: message types and CDR (types), conversions to and from our wire messages (convert)."""
