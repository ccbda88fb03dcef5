"""The ROS 2 bridge: the cell's live messages republished as ROS 2 topics (rmw_zenoh) and on Foxglove."""
