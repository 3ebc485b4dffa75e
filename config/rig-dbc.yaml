# A real rig with devices we have no module for, described by a DBC file (read by cantools):
# a drive and a joint angle sensor. The example's DBC is bowden_rig.dbc beside this file (it
# ships with it, so an installed copy checks too): point dbc at your own file.
#   bowdend check-config config/rig-dbc.yaml
#
# cantools packs and scales the signals; the adapter only converts physical values:
#   drive:   motor rad = value · rad_per_unit, joint rad = motor turns · rad_per_turn
#   encoder: joint rad = sign · value · 2π / counts_per_rev + offset_rad
#            (counts_per_rev = signal units per revolution: 360 for degrees)
# Standard (11-bit) and extended (29-bit, J1939-style) ids both work. Such devices rarely
# listen to SYNC: set sync: true on one that does.

can:
  interface: socketcan
  channel: can0

loop: {rate_hz: 1000, spin_us: 200, priority: 50, cpus: [1], lock_memory: true}

motor:
  protocol: dbc
  dbc: bowden_rig.dbc              # a relative path is read from this file's folder
  feedback_message: DRIVE_FB       # message with the position feedback (cyclic from the drive)
  feedback_signal: ActualPosition  # its position signal (here degrees)
  command_message: DRIVE_CMD       # message we send every tick
  command_signal: TargetPosition
  rad_per_unit: 0.0174532925       # motor rad per signal unit (degrees → rad)
  command_values: {MaxCurrent: 5.0}   # the command message's other signals (DBC initial value or 0 if omitted)
  enable_message: DRIVE_CTRL       # sent once to enable ("" = none) ...
  enable_values: {Enable: 1}
  disable_message: DRIVE_CTRL      # ... and to disable
  disable_values: {Enable: 0}
  status_signal: State             # in the feedback message: enabled when it equals enabled_value
  enabled_value: 1
  fault_signal: Fault              # in the feedback message: non-zero is a fault, named by its VAL_ table
  sync: false
  node_id: 1                       # unused by the dbc protocol
  rad_per_turn: 6.283185307

joint:
  protocol: dbc
  dbc: bowden_rig.dbc              # a relative path is read from this file's folder
  position_message: JOINT_ENC
  position_signal: JointAngle
  counts_per_rev: 360              # signal units per revolution (degrees)
  fault_signal: EncoderError
  sync: false

controller: {mode: adaptive, preview_s: 0.010, transport_ticks: 2, rate_limit: 10.0}
reference: {kind: sine, amplitude: 0.2, frequency: 0.5}
safety: {feedback_timeout: 0.01, startup_timeout: 3.0}
sim: {enabled: false}
log: {path: "/var/lib/bowdend/bowdend-{time}.mcap"}
