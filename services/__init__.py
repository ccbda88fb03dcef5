"""The deployed processes, one package each: camera_replay, classifier, planner, tasker,
robot_sim and panel (``python -m handover.services.<name>``), and franka, which takes
robot_sim's place on a real Franka arm or franky-sim.

A service package never imports another service package, the simulated world or the
composition: services talk only through the messages in ``handover.shared``. A test over the
imports holds this (tests/test_layout.py); docs/architecture.md gives the whole layout.
"""
