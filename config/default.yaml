# bowdend's embedded default: a simulated Bowden-cable rig on a python-can
# virtual bus, in this process. Every key is documented in docs/configuration.md.
can: {interface: virtual, channel: bowden}
loop: {rate_hz: 1000}
motor: {protocol: odrive, node_id: 1, rad_per_turn: 6.283185307}   # joint rad per motor turn
joint: {protocol: cia406, node_id: 5, counts_per_rev: 16384}
controller:
  mode: adaptive          # none | fixed | direct | adaptive | hysteresis | bouc-wen
  preview_s: auto         # the drive's lag, found online (a number fixes it: the sim drive's is 0.010)
reference: {kind: sine, amplitude: 0.2, frequency: 0.5}
safety:
  # With sim.schedule: inline (the default here) the simulated nodes answer before every
  # tick; with sim.schedule: thread their thread shares this process's CPU and GIL and can
  # wait tens of ms for a CPU on a loaded machine, hence 0.2 s. Real drives do not: keep
  # the 10 ms default (or less) on a rig.
  feedback_timeout: 0.2
sim:
  enabled: true
  plant:
    kind: bowden
    bend: {start_deg: 90, end_deg: 180, t_start: 15.0, t_end: 25.0}
log: {path: "logs/bowdend-{time}.mcap"}
