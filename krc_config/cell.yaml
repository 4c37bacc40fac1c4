# The cell: the one file a user edits to describe an installation.
# Units: SI unless the key names its unit (_deg, _ms, _deg_s ...).
# Defaults describe the cell of the design reference: a 1000 kg, 2 x 2 x 0.3 m platform on four
# 3 m steel cables, a KR 20 R1820-2 E upright on top (slave, dumbbell) and one hanging below
# (master, duster). Network values fit the bundled emulator on loopback, so its KRC files are
# written with `rsi-controller krc-config --emulator`; for the cabinets set listen_host to the
# sensor PC's address on the KRC's RSI network and krc_ip to each cabinet's RSI address
# (docs/krc-setup.md). Variants: ipo_fast/cell.yaml (4 ms), rsi5/cell.yaml (KSS 8.5+).

links:
  master:
    role: master
    listen_host: 127.0.0.1      # the sensor PC's address the KRC sends to (IP_NUMBER)
    listen_port: 49152          # PORT of this KRC's Ethernet config
    krc_ip: 127.0.0.1           # only datagrams from this address are accepted
    sentype: ImFree             # SENTYPE, written as <Sen Type="...">
    cycle_ms: 12                # 12: RSI_ON(#RELATIVE, #IPO); 4: #IPO_FAST
    rsi_version: 3              # 3: KSS 8.3/8.4 (.rsi.xml); 4 or 5: KSS 8.5+ (.rsix)
    correction_mode: relative   # relative: AK are per-cycle increments; absolute: total offset
    timeout_cycles: 100         # late/invalid replies tolerated before RSI stops (ETHERNET Timeout)
    precision: 6
    start_pose_deg: [0.0, -100.0, 110.0, 0.0, -30.0, 0.0]
    send:                       # KRC -> sensor PC, in this order; IPOC is appended by the KRC
      - {tag: DEF_RIst}
      - {tag: DEF_RSol}
      - {tag: DEF_AIPos}
      - {tag: DEF_ASPos}
      - {tag: DEF_Delay}
    receive:                    # sensor PC -> KRC
      - {tag: AK.A1, holdon: 0}
      - {tag: AK.A2, holdon: 0}
      - {tag: AK.A3, holdon: 0}
      - {tag: AK.A4, holdon: 0}
      - {tag: AK.A5, holdon: 0}
      - {tag: AK.A6, holdon: 0}
      - {tag: Stop, type: BOOL, holdon: 0}
  slave:
    role: slave
    listen_host: 127.0.0.1
    listen_port: 49153
    krc_ip: 127.0.0.1
    sentype: ImFree
    cycle_ms: 12
    rsi_version: 3
    correction_mode: relative
    timeout_cycles: 100
    precision: 6
    start_pose_deg: [0.0, -107.54, 140.0, 0.0, 57.54, 0.0]  # Eq. 17 optimum (control/posture.py): joint 6 vertical, kappa 23.1
    send:
      - {tag: DEF_RIst}
      - {tag: DEF_RSol}
      - {tag: DEF_AIPos}
      - {tag: DEF_ASPos}
      - {tag: DEF_Delay}
    receive:
      - {tag: AK.A1, holdon: 0}
      - {tag: AK.A2, holdon: 0}
      - {tag: AK.A3, holdon: 0}
      - {tag: AK.A4, holdon: 0}
      - {tag: AK.A5, holdon: 0}
      - {tag: AK.A6, holdon: 0}
      - {tag: Stop, type: BOOL, holdon: 0}

camera:
  listen_host: 127.0.0.1
  listen_port: 49160
  source_ip: 127.0.0.1          # the tracking PC
  # The platform target's body id AS ON THE WIRE: DTrack2's output numbers bodies from 0,
  # its GUI from 1, so the body the GUI lists as "body 2" is body_id: 1 here.
  body_id: 1
  body_to_platform: {xyz: [0.0, 0.0, 0.0], rpy_deg: [0.0, 0.0, 0.0]}
  period_ms: 80
  latency_ms: 60
  velocity_filter_tau_ms: 80
  stale_after_ms: 300
  frozen_after_frames: 6

model:
  arm_file: ../models/kr20_r1820_2_e.yaml
  gravity: 9.81
  platform:
    mass: 1000.0
    size: [2.0, 2.0, 0.3]
    com_offset: [0.0, 0.0, 0.0]
  cables:                       # tension-only springs, anchor (inertial) <-> attachment (platform)
    stiffness: 2.2e6            # N/m axial, 12 mm steel rope
    damping: 2.0e3              # N s/m axial
    anchors:
      - [1.0, 1.0, 3.15]
      - [-1.0, 1.0, 3.15]
      - [-1.0, -1.0, 3.15]
      - [1.0, -1.0, 3.15]
    attachments:
      - [1.0, 1.0, 0.15]
      - [-1.0, 1.0, 0.15]
      - [-1.0, -1.0, 0.15]
      - [1.0, -1.0, 0.15]
  structural_damping: [20.0, 20.0, 200.0, 20.0, 20.0, 10.0]
  mounts:                       # arm base frames in the platform frame
    slave: {xyz: [0.0, 0.0, 0.15], rpy_deg: [0.0, 0.0, 0.0]}
    master: {xyz: [0.0, 0.0, -0.15], rpy_deg: [180.0, 0.0, 0.0]}
  payloads:                     # parts in the tool0 frame (z out of the flange)
    master:
      name: duster
      parts:
        - {mass: 3.0, com_xyz: [0.0, 0.0, 0.6], inertia_diag: [0.36, 0.36, 0.001]}
    slave:
      name: dumbbell
      parts:
        - {mass: 9.0, com_xyz: [0.4, 0.0, 0.05], inertia_diag: [0.013, 0.013, 0.013]}
        - {mass: 9.0, com_xyz: [-0.4, 0.0, 0.05], inertia_diag: [0.013, 0.013, 0.013]}
  armature: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]

limits:
  position_margin_deg: 5.0      # kept free inside each software limit switch
  velocity_fraction: 0.9        # of the arm's rated axis velocity
  acceleration_fraction: 1.0    # of KUKA's worst-case ramp (safe default)
  master: {}
  slave: {}

controller:
  mode: ff+fb                   # none | ff | fb | ff+fb
  variant: decoupled            # decoupled (Eq. 18-19) | 3joint | full (Eq. 11)
  combine: qp                   # sum (the paper) | qp (feedback inside the constrained QP)
  # Eq. 22 damping on the platform's vx, vy (N s/m) and wz (N m s/rad). The paper's "fast" set
  # diag(1.0, 1.0, 300) and "slow" set diag(0.5, 0.5, 50) only damp this 1.5 t cell when the
  # translational gains are read per millimetre (1.0 N s/mm = 1000 N s/m): taken as N s/m they
  # would give a 3000 s decay. 1000 N s/m is a damping ratio of ~0.19 at the 3.5 s sway.
  kd: [1000.0, 1000.0, 300.0]
  anti_windup: true
  feedback_leak_per_s: 0.2
  slack_weight: 1.0e6
  rotation_weight: 0.01         # yaw momentum weight relative to translation: translation first
  # Long idling and many repetitions (docs/experiments.md, "idle"): the idle settings are
  # homing 10 s with limit [1.5, 1.5, 0.5], frame integration true, rest gain 0.2; off by
  # default (with all of them the cars measured 8-11 % more sway while the master moves; the
  # rest gain alone was no worse on the demo, see there).
  homing_time_constant_s: 0.0   # master resting: slave back to its start pose (control/homing.py); 0: off
  feedback_frame_integration: false  # integrate each camera sample over its own span (feedback.py)
  homing_momentum_limit: [0.3, 0.3, 0.1]  # N s, N s, N m s the homing may push the platform with
  homing_while_moving: false    # keep the homing's null-space part during the task
  feedback_rest_gain: 1.0       # feedback gain while the master rests in camera noise (control/rest.py); 1: off
  observer: false               # sway observer (control/observer.py); needs camera.latency_ms right
  # Online identification of the payloads and the arms' link masses from the platform's
  # measured motion, fed into the feedforward (control/identify.py, docs/design.md section 8).
  # On: the car-dusting demo's sway 0.13 -> 0.09 mm RMS, yaw 0.07 -> 0.03 mrad (docs/experiments.md,
  # "identify"); bounded, rate-limited, frozen when the camera disagrees; ignored without ff.
  identification:
    enabled: true
    payload_mass_range: 0.5       # each payload's mass (and inertia) within +-50 % of the cell's
    payload_com_range_m: 0.05     # each payload's centre of mass within 50 mm of the cell's
    link_mass_range: 0.1          # each arm link within +-10 % of the arm data
    camera_noise: [3.0e-4, 3.0e-4, 2.0e-4]  # m, m, rad per camera frame
    force_noise: [0.1, 0.1, 0.03] # N, N, N m per sqrt(s) the linear sway model leaves out
    drift_per_s: 0.005            # parameters' random walk, prior standard deviations per s
    rate_limit_per_s: 0.02        # the feedforward's parameters move at most 2 % of a range per s
    gate: 16.3                    # chi-square (3 dof, 99.9 %): a frame above is inconsistent
    min_excitation: 1.0e-4        # share of the prior variance a frame must remove, to be used
    max_frame_gap_s: 0.3          # a longer camera gap restarts the filters

task:
  file: tasks/car_dusting.yaml
  source: stream                # stream: the controller streams the master task; krc: KRL runs it
  rest_s: 30.0

safety:
  ramp_down_cycles: 50
  link_silent_cycles: 25          # 300 ms without a packet -> link down (a KRC has Timeout 100)
  max_solver_failures: 5
  # The KRC's servo as the service models it, to predict AIPos from the commanded axes: the
  # drives see a setpoint this many interpolation cycles late, through a first-order lag. A
  # reading that strays from the prediction by more than following_margin_deg (plus what the
  # lag itself explains) means the KRC is not applying the corrections: fault.
  servo_delay_cycles: 1
  servo_lag_ms: 12.0
  following_margin_deg: 0.25
  # Master link lost, the slave compensates the master's braking as its KRC does it: streamed,
  # the KRC holds its last setpoint and the drives (the servo model above) bring the arm there;
  # run by KRL (task.source krc), the motion goes on until RSI breaks off after timeout_cycles,
  # then the arm brakes at this fraction of its rated (worst-case) acceleration.
  master_braking_fraction: 1.0

service:
  log_format: json
  log_level: info
  summary_period_s: 1.0
  record_max_cycles: 1000
  # A recording's part file is closed (its footer written) after this many seconds: what a
  # kill or power loss can lose is the open part, so at most this long plus one chunk of rows.
  record_part_s: 30
  # Prometheus/OpenMetrics endpoint, opt-in (see deploy/grafana-dashboard.json): uncomment to
  # serve http://127.0.0.1:9464/metrics. Bind 0.0.0.0 only on a trusted cell network.
  # metrics:
  #   host: 127.0.0.1
  #   port: 9464
  realtime:
    gc_freeze: true
    sched_fifo_priority: 0      # e.g. 80 on the sensor PC (needs CAP_SYS_NICE)
    cpu_affinity: []
    lock_memory: true           # mlockall (the unit's LimitMEMLOCK=infinity), when permitted
    cpu_dma_latency: true       # hold /dev/cpu_dma_latency at 0 while running, when permitted
    event_loop: uvloop          # uvloop | asyncio (uvloop falls back to asyncio if not installed)
    # Poll the sockets busily from poll_lead_ms before the next KRC packet is due until it is
    # answered or poll_tail_ms after (0: off), under SCHED_FIFO only; the CPU cost is in the
    # summary (poll_window).
    poll_lead_ms: 0.3           # measured in docs/design.md section 6
    poll_tail_ms: 0.5
    poll_warm: true             # parse and encode the last packet once as the window opens
