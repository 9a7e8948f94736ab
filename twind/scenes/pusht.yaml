# PushT: a Franka Panda with a cylindrical pusher pushes a T-block to a goal pose.
# Units: metres, kilograms, seconds; poses in the world frame (table top at z = 0,
# robot base at the origin, x away from the robot). Cameras use OpenCV axes.
name: pusht

physics:
  rate: 60            # twin ticks per second
  substeps: 8         # physics steps per tick (dt = 1/480 s)
  integrator: implicitfast
  cone: elliptic      # pyramidal cones made push outcomes depend on block heading
  iterations: 50

ground:
  z: 0.0
  friction: 0.5
  color: [0.55, 0.52, 0.47]
  size: [1.0, 1.0]

bodies:
  - name: tblock
    # The PushT T: a 20 x 5 cm bar over a 5 x 15 cm stem, one layer of spheres.
    shape: {kind: tblock, bar: [0.20, 0.05], stem: [0.05, 0.15]}
    sphere_radius: 0.0125
    mass: 0.25
    friction: 0.5
    color: [0.80, 0.22, 0.20]
    visual_forces: true
    # collides as the T's two boxes: the one layer of spheres is rounded at the top, and a
    # pusher running 2 cm high rode over it (the block then moved half as far as the
    # real one: bench/RESULTS.md, ninth session); the spheres still give the inertia
    collision: shape
    correction_dofs: planar   # visual forces in x, y and yaw only (it rests on the table)
    init_pose: {pos: [0.55, 0.0, 0.0], yaw_deg: 0}
    goal_pose: {pos: [0.55, 0.10, 0.0], yaw_deg: 45}

robot:
  model: panda        # example-robot-data's Panda; fingers replaced by the pusher
  base: {pos: [0.0, 0.0, 0.0], yaw_deg: 0}
  # pusher tip at (0.42, -0.18, 0.06), tool vertical
  q_init: [-0.365, 0.3109, -0.0337, -2.5265, 0.0344, 2.8371, 0.3563]
  kp: [4500, 4500, 3500, 3500, 2000, 2000, 2000]
  kv: [450, 450, 350, 350, 200, 200, 200]
  armature: 0.1
  gravcomp: true      # robot links ignore gravity (paper, supplement)
  tool: {link: panda_hand, radius: 0.012, length: 0.10, offset: 0.0, mass: 0.1, friction: 0.3}

cameras:
  # Real cameras (their frames correct the twin). 480x270, ~60 deg vertical FOV.
  - name: front
    real: true
    width: 480
    height: 270
    fovy_deg: 55
    look_at: {eye: [1.15, 0.0, 0.55], target: [0.55, 0.0, 0.0]}
  - name: left
    real: true
    width: 480
    height: 270
    fovy_deg: 55
    look_at: {eye: [0.65, 0.65, 0.60], target: [0.55, 0.0, 0.0]}
  - name: right
    real: true
    width: 480
    height: 270
    fovy_deg: 55
    look_at: {eye: [0.65, -0.65, 0.60], target: [0.55, 0.0, 0.0]}
  # Virtual cameras (rendered by the twin for policies and the dashboard).
  - name: top
    real: false
    width: 240
    height: 240
    fovy_deg: 50
    look_at: {eye: [0.55, 0.0, 0.9], target: [0.55, 0.0, 0.0], up: [1, 0, 0]}
    rate: 10
  - name: wrist
    real: false
    attach: panda_hand
    width: 160
    height: 120
    fovy_deg: 70
    # camera frame in the hand frame: 5 cm behind the flange, looking along the tool
    T: [[0, -1, 0, 0.06], [1, 0, 0, 0.0], [0, 0, 1, 0.02], [0, 0, 0, 1]]
    rate: 10

correction:
  # Visual-force correction (online mode). Gains are accelerations (scaled by each
  # body's mass / inertia); the integral term overcomes static friction.
  iterations: 3       # optimizer iterations per tick
  lr_pos: 0.0015      # Adam step of the visual pose estimate, m per iteration
  lr_rot: 0.01        # rad per iteration
  kp_force: 600.0
  ki_force: 1500.0
  kd_force: 40.0
  kp_torque: 600.0
  ki_torque: 1500.0
  kd_torque: 40.0
  integral_limit: 0.01
  loss: l1            # l1 | l2 | huber
  max_force: 5.0      # N (a few times the block's friction)
  max_torque: 0.3     # N m
  stale_s: 0.5        # frames older than this are ignored
  # masks: pixels a camera's correction leaves out (a person, a cable, a screen), per
  # real camera: rectangles as fractions [u0, v0, u1, v1] of the image, and/or a mask
  # image (white = compare, black = ignore; a path relative to this file), e.g.
  #   masks:
  #     front: {ignore: [[0.0, 0.0, 1.0, 0.1]], image: masks/front.png}
