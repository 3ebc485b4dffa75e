# Two cables in one loop (e.g. an exosuit's hip and knee): one clock, one SYNC per bus,
# each axis its own drive, encoder, controller state, reference and log channels
# (/bowdend/hip/tick, /bowdend/knee/tick). A fault on either axis stops both: the cables
# usually share a mechanism (docs/configuration.md, "Several cables").
#   bowdend check-config config/rig-two-axes.yaml
#   bowdend run -c config/rig-two-axes.yaml --duration 30 --log runs/today.mcap
# At 1 kHz one ODrive + CiA 406 pair takes ~42 % of a 1 Mbit/s bus, so the two cables sit on
# two buses; the start-up check refuses (exit 2) a bus their traffic would overfill.
# Simulated on a laptop: config/sim-two-axes.yaml.

can: {interface: socketcan, channel: can0}   # the buses of the axes that give no can: of their own

loop:
  rate_hz: 1000
  priority: 50
  cpus: [1]
  lock_memory: true

controller:                 # defaults of every axis (an axis may override any key)
  mode: adaptive
  preview_s: auto

safety:                     # the loop's keys (max_missed, bus_bitrate, ...) live only here
  feedback_timeout: 0.01
  max_error: 0.75

axes:
  - name: hip
    motor: {protocol: odrive, node_id: 1, rad_per_turn: -0.314159}
    joint: {protocol: cia406, node_id: 5, counts_per_rev: 16384}
    reference: {kind: sine, amplitude: 0.2, frequency: 0.5}
    safety: {joint_limits: [-1.0, 1.0]}
  - name: knee
    can: {interface: socketcan, channel: can1}
    motor: {protocol: odrive, node_id: 2, rad_per_turn: 0.314159}
    joint: {protocol: cia406, node_id: 6, counts_per_rev: 16384}
    controller: {gamma_m: 0.5}
    reference: {kind: triangle, amplitude: 0.3, frequency: 0.25}
    safety: {joint_limits: [-0.2, 1.6]}
