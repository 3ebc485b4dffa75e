# A real rig: ODrive (firmware 0.6, CANSimple) on the motor, a CiA 406 absolute
# encoder on the joint, both on can0 through SocketCAN at 1 Mbit/s.
# Bring can0 up first (see systemd/ and docs/service.md), then:
#   bowdend check-config config/rig-odrive.yaml
#   bowdend run -c config/rig-odrive.yaml --duration 30 --log runs/today.mcap

can:                       # passed unchanged to python-can's can.Bus(**can)
  interface: socketcan
  channel: can0
  # bitrate is set on the interface (ip link / systemd-networkd), not here, for socketcan

loop:
  rate_hz: 1000            # the ODrive must send encoder estimates every 1 ms:
                           # odrv.axis0.config.can.encoder_msg_rate_ms = 1
  spin_us: 200             # busy-wait the last 200 us before each deadline
  priority: 50             # SCHED_FIFO priority of the loop thread (null: do not ask)
  cpus: [1]                # pin the loop thread; isolate this CPU on the rig PC if you can
  lock_memory: true        # mlockall, so no page fault stalls a tick

motor:
  protocol: odrive
  node_id: 1               # odrv.axis0.config.can.node_id
  rad_per_turn: -0.314159  # joint rad per motor turn: a 20:1 reduction, sign flips direction
  feedback: cyclic         # cyclic (encoder_msg_rate_ms) or rtr (we ask every tick)
  enable_timeout_s: 3.0
  align_to_joint: true     # at start, shift the motor zero so motor == joint
  # The drive's own watchdog (a killed bowdend stops the motor too): written over CAN (RxSdo)
  # while enabling and read back. The endpoint ids depend on the firmware build: give the
  # flat_endpoints.json ODrive publishes for it, or the two ids; without either the drive's
  # watchdog is left as configured with odrivetool.
  # flat_endpoints: /etc/bowdend/odrive-0.6.10-flat_endpoints.json
  watchdog_timeout_s: null # null: 0.1 s when the ids are known; 0: never touch the watchdog

joint:
  protocol: cia406
  node_id: 5
  counts_per_rev: 16384    # 14-bit single-turn resolution
  sign: 1
  offset_rad: 0.0          # joint zero, added after scaling

controller:
  mode: adaptive           # none | fixed | direct | adaptive
  preview_s: 0.010         # the drive's position-loop lag (identify it from a log)
  transport_ticks: 2       # command sent at k is first seen in the sample read at k+2
  rate_limit: 10.0         # rad/s at the joint: caps the inverse's switching step
  initial: {m: 1.0, c_r: 0.0, c_l: 0.0}
  # gamma, kappa, sigma0, M0 are derived when omitted (see docs/control.md)

reference: {kind: sine, amplitude: 0.2, frequency: 0.5}   # offset: null = joint position at start

safety:
  feedback_timeout: 0.01   # s of ticks without a fresh sample before it is a fault
  startup_timeout: 3.0

sim: {enabled: false}

log:
  path: "/var/lib/bowdend/bowdend-{time}.mcap"
  chunk_kib: 32
  compression: zstd
