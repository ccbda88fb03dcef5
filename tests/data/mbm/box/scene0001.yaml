# A PlanningScene as MotionBenchMaker writes it (through robowflex's YAML encoder): points and
# quaternions as flow lists, primitive types as words, headers in the world frame left out.
# Hand-made for the tests (the numbers are ours): a table, a can, a wall, a tilted cover.
name: box0001
robot_state:
  joint_state:
    name: [panda_finger_joint1, panda_finger_joint2, panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
    position: [0.035, 0.035, 0, -0.785, 0, -2.356, 0, 1.571, 0.785]
robot_model_name: panda
fixed_frame_transforms:
  - child_frame_id: world
    transform:
      translation: [0, 0, 0]
      rotation: [0, 0, 0, 1]
  - child_frame_id: panda_link0
    transform:
      translation: [0, 0, 0]
      rotation: [0, 0, 0, 1]
allowed_collision_matrix:
  entry_names: [panda_hand, panda_leftfinger]
  entry_values:
    - [false, true]
    - [true, false]
world:
  collision_objects:
    - id: table
      pose:
        position: [0, 0, 0]
        orientation: [0, 0, 0, 1]
      primitives:
        - type: box
          dimensions: [0.7, 1.4, 0.04]
      primitive_poses:
        - position: [0.65, 0, -0.02]
          orientation: [0, 0, 0, 1]
    - id: Can1
      pose:
        position: [0, 0, 0]
        orientation: [0, 0, 0, 1]
      primitives:
        - type: cylinder
          dimensions: [0.14, 0.03]
      primitive_poses:
        - position: [0.75, 0.3, 0.07]
          orientation: [0, 0, 0, 1]
    - header:
        frame_id: panda_link0
      id: wall
      pose:
        position: [0.55, 0, 0.175]
        orientation: [0, 0, 0, 1]
      primitives:
        - type: box
          dimensions: [0.3, 0.04, 0.35]
      primitive_poses:
        - position: [0, 0, 0]
          orientation: [0, 0, 0, 1]
    - id: cover
      pose:
        position: [0, 0, 0]
        orientation: [0, 0, 0, 1]
      primitives:
        - type: box
          dimensions: [0.5, 0.5, 0.02]
      primitive_poses:
        - position: [0.9, 0, 1.2]
          orientation: [0, 0.383, 0, 0.924]
