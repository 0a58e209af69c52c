# vista-rt configuration. This file spells out the built-in defaults: loading it gives exactly
# the defaults of vista_rt.config.Config (tests/unit/test_configio.py checks that).
#
#   vista-rt config show                      the effective configuration after overrides
#   vista-rt config validate [PATH]           check a file (one line per problem)
#   vista-rt --config my.yaml --set runtime.rate_hz=30 run ...
#
# Units are SI everywhere: metres, seconds, newtons, radians, Hz. Poses are
# [x, y, z, rx, ry, rz] in the arm's base frame (rotation vector, as ur_rtde uses).
# Unknown keys are refused, so a typo never silently falls back to a default.

# ---------------------------------------------------------------------------- hardware (HAL)
# Every device picks a backend by name. The sim devices share one MuJoCo world and cannot be
# mixed with real ones. Real backends, for reference (each needs its SDK, see README):
#   arm:     {backend: ur3, host: 192.168.1.10}            # ur-rtde; runtime.time_mode: realtime
#   gripper: {backend: dynamixel, port: /dev/ttyUSB0}      # or {backend: robotiq, port: ...}
#   cameras: {global: {backend: realsense, serial: "f1234567"}, wrist: {backend: realsense, serial: "..."}}
hal:
  arm:
    backend: sim                   # sim | ur3
    limits:                        # the arm's own TCP limits (UR3 controller defaults, 0.5 kg payload)
      max_tcp_speed: 1.0           # m/s
      max_tcp_accel: 4.0           # m/s^2
      max_tcp_angular_speed: 3.0   # rad/s
      max_tcp_angular_accel: 10.0  # rad/s^2
    protective_stop_force: 150.0   # N of TCP contact force that trips a protective stop (as the UR does)
    home_pose: [0.0, -0.3, 0.25, 3.14159265, 0.0, 0.0]  # m, m, m, rad, rad, rad: TCP pointing down
    state_latency_s: 0.0           # s, simulated transport delay of the state stream
  gripper:
    backend: sim                   # sim | dynamixel | robotiq
    width_min: 0.0                 # m, fully closed opening between the finger roots
    width_max: 0.085               # m, fully open
    max_speed: 0.1                 # m/s
    max_force: 40.0                # N, grip force limit
    finger:                        # passive fin-ray finger: inner edge = chain of links on spring hinges
      n_links: 8                   # links per inner edge (>= 6)
      length: 0.08                 # m, root to tip
      bend_stiffness: 0.6          # N·m/rad per hinge, in the finger plane (x-bending)
      twist_stiffness: 1.5         # N·m/rad per hinge, out of plane (z-bending)
      damping: 0.02                # N·m·s/rad per hinge
      friction: 1.2                # sliding friction coefficient of the finger pads
    command_latency_s: 0.0         # s, simulated delay before a width command takes effect
  cameras:
    global:                        # over the workspace (L515-like)
      backend: sim                 # sim | realsense
      width: 320                   # px
      height: 240                  # px
      fps: 20.0                    # Hz
      serial: ""                   # device serial (realsense); empty for sim
      fovy_deg: 58.0               # degrees, vertical field of view
      depth_noise_std: 0.0         # m, Gaussian depth noise at 1 m (grows with depth^2)
      depth_hole_fraction: 0.0     # 0..1, fraction of depth pixels dropped to 0
      drop_probability: 0.0        # 0..1, probability that a frame is not delivered
      near: 0.02                   # m, near clipping plane
      far: 3.0                     # m, far clipping plane
    wrist:                         # above the fingers, sees both inner edges (D405-like); null: no wrist camera
      backend: sim                 # sim | realsense
      width: 424                   # px
      height: 240                  # px
      fps: 20.0                    # Hz
      serial: ""                   # device serial (realsense)
      fovy_deg: 58.0               # degrees
      depth_noise_std: 0.0         # m
      depth_hole_fraction: 0.0     # 0..1
      drop_probability: 0.0        # 0..1
      near: 0.02                   # m
      far: 3.0                     # m
    tactile: null                  # simulated visuo-tactile pad on the fingers (tdf-dm baseline); null: none;
                                   #   --set hal.cameras.tactile.backend=sim turns it on (64x64 at 20 Hz,
                                   #   both fingers side by side; settings: hw.config.SimTactileConfig)
  sim:                             # the simulated world (used by the sim backends only)
    timestep: 0.002                # s per physics step (<= 0.01)
    table_height: 0.0              # m, table top in the base frame
    object:                        # the graspable object of the tabletop scene
      shape: box                   # box | cylinder
      width: 0.04                  # m across the grasp
      height: 0.06                 # m
      mass: 0.05                   # kg
      friction: 0.9                # sliding friction coefficient
      position: [0.0, -0.3]        # m, x and y on the table (base frame)
      position_noise: 0.0          # m, uniform noise on x and y (seeded)
    faults: []                     # injected faults, e.g. [{kind: camera_stop, target: wrist, at_s: 1.0}]
                                   #   kinds: camera_stop camera_freeze arm_disconnect arm_protective_stop
                                   #          gripper_timeout device_hang physics_blowup; at_s = sim seconds after episode start
    realtime_factor: 1.0           # sim seconds per wall second (realtime mode only)
    renderer: process              # process: each sim camera draws in a child process (off the GIL);
                                   #   thread: on the world's one GL thread in this process

# ---------------------------------------------------------------------------- runtime
runtime:
  rate_hz: 20.0                    # Hz, control tick (cameras, perception, policy, command); 0 < rate <= 200
  time_mode: lockstep              # lockstep: virtual clock, deterministic, faster than real time (sim only)
                                   # realtime: wall clock (required for real hardware)
  budgets:                         # s, latency budget per stage; each must be shorter than 1 / rate_hz
    camera: 0.04                   # s, capture latency: exposure (or render) timestamp -> frame in its ring
    perception: 0.015              # s, VDF + energy gating
    policy: 0.045                  # s, one policy step (action chunk)
    command: 0.01                  # s, safety guard + sending to the arm and gripper
  phases:                          # s, offset of each task inside the tick (state and cameras run at 0)
    perception: 0.016              # perception <= policy <= command
    policy: 0.03                   # the watchdog runs at the same offset, just before the policy
    command: 0.032                 # s
  staleness:                       # s, maximum age of each input before it counts as stale
    camera: 0.15                   # s, newest camera frame
    arm_state: 0.1                 # s, arm state (two ticks; the ur3 backend also flags a stale controller clock)
    gripper_state: 0.15            # s, gripper state
    perception: 0.15               # s, newest VDF
  watchdog:                        # escalation: hold -> stop (servo stop) -> protective stop (latched)
    overruns_before_stop: 3        # consecutive budget overruns that escalate to stop
    rejects_before_stop: 3         # consecutive safety-guard rejections (NaN, out of box, ...) -> stop
    stale_factor_stop: 2.0         # an input stale for this many times its limit -> stop
    device_timeout_s: 0.25         # s, bound on any single device call
    arm_watchdog_hz: 10.0          # Hz, robot-side watchdog (ur_rtde setWatchdog); not kicked in time -> stop
    enforce_budgets: realtime      # always | realtime | never: where budget overruns escalate (in lockstep,
                                   #   compute time does not move the virtual clock: overruns are only counted)
  ring_capacity: 64                # entries per ring buffer (4..4096)
  latency_file: null              # tools/calibrate_latency.py output: capture/state times corrected, commands sent early (null: all 0)

# ---------------------------------------------------------------------------- safety guard
safety:
  workspace:                       # m, box in the base frame that every TCP target must stay inside
    min: [-0.3, -0.55, 0.005]      # x, y, z
    max: [0.3, -0.1, 0.45]         # x, y, z
  max_tcp_speed: 0.25              # m/s (must not exceed hal.arm.limits.max_tcp_speed)
  max_tcp_accel: 1.5               # m/s^2
  max_tcp_angular_speed: 1.0       # rad/s
  max_gripper_increment: 0.004     # m per gripper command
  max_gripper_force: 30.0          # N
  max_deformation_energy: 0.012    # m (E_spatial); closing further beyond this is refused

# ---------------------------------------------------------------------------- perception
perception:
  mode: auto                       # auto: vision when available, else the sim oracle (named as such)
                                   # oracle: VDF from simulator ground truth (refused on real hardware)
                                   # vision: the wrist-camera pipeline
  n_points: 16                     # N samples along each finger (VDF is N x 4: dxL, dzL, dxR, dzR)
  horizon: 4                       # T frames of VDF given to the policy
  energy:                          # Energy Aggregation Denoising (paper Eq. 3-5)
    tau_noise: 0.00005             # m, per-point noise floor (sim camera; a real one: calibrate-noise-floor)
    e_mid: 0.0002                  # m, sigmoid centre
    k: 25000.0                     # 1/m, sigmoid gain
    alpha: 0.8                     # EMA factor (0 < alpha <= 1)
  calibration_file: null           # path written by `vista-rt calibrate-noise-floor`; null: use the values above

# ---------------------------------------------------------------------------- policy
policy:
  name: auto                       # auto: the task's shipped VISTA checkpoint if there is one, else the expert;
                                   # expert; scripted-grasp; or a learned variant (vista, dp3, dp3-wrist, ...)
  checkpoint: null                 # learned variants: checkpoint (.json/.safetensors); null: the task's shipped one
  threads: 2                       # torch threads for learned-policy inference
  compile: false                   # learned: UNet step through torch.compile (C++ compiler; ~1 min at first load, then cached)
  inference_steps: null            # learned: DDIM steps per chunk; null: the checkpoint's
  replan_lead: null                # next inference starts with this many actions left; null: ceil(p99 / period) + 1
  lockstep_latency_s: 0.0          # s, lockstep only: virtual inference time (the clock holds while it computes)
  n_obs_steps: 2                   # observation window length (ticks)
  n_action_steps: 8                # actions executed per predicted chunk
  close_increment: 0.002           # m per tick (scripted controller)
  contact_threshold: 0.5           # c_t (0..1) above which the scripted controller squeezes, then lifts
  grip_energy: 0.003               # m, E_spatial the scripted controller squeezes to before lifting
  tcp_to_fingertip: null           # m along the tool axis; null: from the simulator's geometry

# ---------------------------------------------------------------------------- task
task:
  name: grasping                   # grasping | cap-unscrewing | calligraphy
  time_limit_s: null              # s, episode time limit; null: the task's own (grasping 12, cap-unscrewing 40, calligraphy 30)
  lift_height: 0.08                # m above the grasp height that counts as lifted
  variants: []                     # variants each episode draws from (seeded): task-specific names, or
                                   #   seen / unseen (the paper's training and held-out sets); []: the task's default set
  disturbance: null                # a task- or camera-level disturbance name (see README); null: none
  options: {}                      # task-specific settings, checked by the task itself (see README)

# ---------------------------------------------------------------------------- recorder
recorder:
  enabled: true                    # record every episode (vista-rt run --no-record turns it off)
  out_dir: runs                    # recordings go to <out_dir>/<UTC time>-<task>/ (zarr v3)
  cameras: [global, wrist, tactile] # camera streams to record (a subset, or []); unconfigured ones are skipped
  image_every: 1                   # record every k-th camera frame
  flush_interval_s: 0.5            # s, at most this much is lost if the process is killed (<= 1)

# ---------------------------------------------------------------------------- logging (stderr)
logging:
  level: info                      # debug | info | warning | error
  format: console                  # console | json

seed: 0                            # base seed; episode i uses seed + i
episodes: 1                        # episodes per `vista-rt run`
