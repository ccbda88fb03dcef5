# A MotionPlanRequest as MotionBenchMaker writes it (robowflex's YAML encoder): the start state's
# joints in the robot's order (fingers first), a joint goal, flow lists; 1e-05 is a string to
# PyYAML (YAML 1.1 floats need a dot), as C++ writers emit small numbers. Numbers are ours.
workspace_parameters:
  min_corner: [-1, -1, -1]
  max_corner: [1, 1, 1]
start_state:
  joint_state:
    name: [panda_finger_joint1, panda_finger_joint2, panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
    position: [0.035, 0.035, -0.9, 0.3, 1e-05, -2, 0, 2.3, 0.785]
goal_constraints:
  - joint_constraints:
      - joint_name: panda_joint1
        position: 0.9
        tolerance_above: 0.001
        tolerance_below: 0.001
      - joint_name: panda_joint2
        position: 0.3
        tolerance_above: 0.001
        tolerance_below: 0.001
      - joint_name: panda_joint3
        position: 0
        tolerance_above: 0.001
        tolerance_below: 0.001
      - joint_name: panda_joint4
        position: -2
        tolerance_above: 0.001
        tolerance_below: 0.001
      - joint_name: panda_joint5
        position: 0
        tolerance_above: 0.001
        tolerance_below: 0.001
      - joint_name: panda_joint6
        position: 2.3
        tolerance_above: 0.001
        tolerance_below: 0.001
      - joint_name: panda_joint7
        position: 0.785
        tolerance_above: 0.001
        tolerance_below: 0.001
planner_id: RRTConnectkConfigDefault
group_name: panda_arm
num_planning_attempts: 1
allowed_planning_time: 60
