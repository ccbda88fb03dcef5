"""Drives a Franka arm (a real Panda or FR3, or franky-sim) behind robot_sim's messages, through franky.

``core.py`` decides (commands to motions, the checks, the state), ``link.py`` speaks franky,
``service.py`` is the shell on the bus. docs/franka.md says how to run it.
"""
