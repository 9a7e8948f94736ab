# The lab: the stand-in *real* PushT cell (not the twin's scene; shares no code with it).
# Units: metres, kilograms, seconds. World frame: table top at z = 0, robot base at the
# origin, x away from the robot. Camera poses use OpenCV axes (x right, y down, z forward).
name: pusht-lab

physics:
  timestep: 0.001        # 1 kHz, the Franka control rate
  integrator: euler      # the joint controller is explicit torque; nothing to gain from implicit
  cone: elliptic         # real friction is isotropic
  iterations: 60
  impratio: 1.0

table:
  # a desk top; the robot is bolted to it at the origin
  center: [0.40, 0.0]
  size: [1.30, 1.30]     # full extent in x and y
  thickness: 0.04
  friction: 0.42
  color: [0.60, 0.56, 0.49]
  grain: 0.06            # texture noise amplitude (wood-ish speckle)

block:
  name: tblock
  # origin at the bar's lower-edge centre on the table: bar spans y in [0, 0.05],
  # stem spans y in [-0.15, 0]
  bar: [0.20, 0.05]
  stem: [0.05, 0.15]
  height: 0.025
  mass: 0.30
  friction: 0.45
  color: [0.76, 0.24, 0.19]
  specular: 0.25
  init_pose: {pos: [0.55, 0.0], yaw_deg: 0.0}

robot:
  # pusher tip at (0.42, -0.18, 0.06), tool vertical
  q_init: [-0.365, 0.3109, -0.0337, -2.5265, 0.0344, 2.8371, 0.3563]
  # joint impedance in the spirit of Franka's internal controller (Nm/rad, Nms/rad)
  stiffness: [3000, 3000, 3000, 2500, 2500, 2000, 2000]
  damping: [100, 100, 100, 80, 40, 35, 30]
  armature: 0.1          # reflected rotor inertia
  joint_friction: 0.05   # Nm of Coulomb friction per joint
  # a target farther than this from the measured position is refused, the way the
  # real robot refuses a discontinuous command (rad)
  max_target_jump: 0.2
  color: [0.93, 0.93, 0.92]
  tool: {link: panda_hand, radius: 0.012, length: 0.10, friction: 0.35,
         color: [0.25, 0.25, 0.27]}

lights:
  - {pos: [0.9, 0.6, 1.8], target: [0.5, 0.0, 0.0], diffuse: 0.65, specular: 0.2,
     castshadow: true, cutoff_deg: 45}
  - {pos: [0.2, -0.8, 1.4], target: [0.5, 0.0, 0.0], diffuse: 0.25, specular: 0.0,
     castshadow: false, cutoff_deg: 60}
ambient: 0.22

render:
  fps: 30
  shadows: true
  shadow_size: 2048
  msaa: 4

cameras:
  # The true calibration of the real cameras (same numbers as twind/scenes/pusht.yaml:
  # fovy 55 deg, look-at poses). intrinsics: [fx, fy, cx, cy] in OpenCV pixels.
  - name: front
    width: 480
    height: 270
    intrinsics: [259.3325871411, 259.3325871411, 240.0, 135.0]
    T_world_cam:
      - [0.0, 0.6757246285, -0.7371541402, 1.15]
      - [1.0, 0.0, 0.0, 0.0]
      - [0.0, -0.7371541402, -0.6757246285, 0.55]
      - [0.0, 0.0, 0.0, 1.0]
  - name: left
    width: 480
    height: 270
    intrinsics: [259.3325871411, 259.3325871411, 240.0, 135.0]
    T_world_cam:
      - [-0.9883716977, 0.1024845879, -0.1123311913, 0.65]
      - [0.1520571843, 0.6661498212, -0.7301527432, 0.65]
      - [0.0, -0.738743071, -0.6739871476, 0.6]
      - [0.0, 0.0, 0.0, 1.0]
  - name: right
    width: 480
    height: 270
    intrinsics: [259.3325871411, 259.3325871411, 240.0, 135.0]
    T_world_cam:
      - [0.9883716977, 0.1024845879, -0.1123311913, 0.65]
      - [0.1520571843, -0.6661498212, 0.7301527432, -0.65]
      - [0.0, -0.738743071, -0.6739871476, 0.6]
      - [0.0, 0.0, 0.0, 1.0]

publish:
  truth_period: 0.01     # s
  info_period: 1.0       # s
  state_period: 0.001    # s; real-time mode publishes measured joints at most this often

# Sim-to-real gap knobs (all neutral here; CLI flags override them).
gap:
  block_offset: [0.0, 0.0, 0.0]   # dx, dy (m), dyaw (deg) added to the block's start pose
  friction_scale: 1.0             # multiplies table, block and tool friction
  mass_scale: 1.0                 # multiplies the block's mass and inertia
  pixel_noise: 0.0                # std of Gaussian noise per pixel channel, 0..255 units
  frame_latency: 0.0              # s between capture and publication
  light_scale: 1.0                # multiplies every light's diffuse and specular
  seed: 0
