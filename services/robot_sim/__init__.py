"""Stands in for the Franka driver: executes trajectories, moves the gripper, publishes RobotState."""
