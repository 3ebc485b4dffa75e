# The example plugin's drive on bowdend's simulated rig, in one process:
#   pip install tests/plugin && bowdend run -c tests/plugin/rig-labdrive.yaml --duration 2
# On a real bus: can: {interface: socketcan, channel: can0} and sim: {enabled: false}.
can: {interface: virtual, channel: labdrive}
loop: {rate_hz: 1000}
motor:
  protocol: labdrive          # the plugin's entry point in bowdend.motors
  node_id: 3
  rad_per_turn: 6.283185307   # joint rad per motor turn
  counts_per_turn: 10000      # the plugin's own keys (LabDriveSettings)
  command_base: 0x300
  status_base: 0x380
joint: {protocol: cia406, node_id: 5, counts_per_rev: 16384}
controller: {mode: adaptive, preview_s: auto}
reference: {kind: sine, amplitude: 0.2, frequency: 0.5}
safety: {feedback_timeout: 0.2}
sim:
  enabled: true               # needs the plugin's simulated node (bowdend.sim_motors)
  plant: {kind: bowden}
log: {path: "logs/labdrive-{time}.mcap"}
