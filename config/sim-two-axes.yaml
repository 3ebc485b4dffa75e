# Two simulated cables in one loop, on two python-can virtual buses, each its own plant:
#   bowdend run -c config/sim-two-axes.yaml --duration 20
#   bowdend replay logs/bowdend-*.mcap            # one row per axis
# The hardware form of the same layout: config/rig-two-axes.yaml.

can: {interface: virtual, channel: bowden-hip}

sim:
  enabled: true             # one simulated rig per axis, on the axis's buses

controller: {mode: adaptive}

axes:
  - name: hip
    motor: {protocol: odrive, node_id: 1}
    joint: {protocol: cia406, node_id: 5}
    reference: {kind: sine, amplitude: 0.2, frequency: 0.5}
  - name: knee
    can: {interface: virtual, channel: bowden-knee}
    motor: {protocol: odrive, node_id: 2}
    joint: {protocol: cia406, node_id: 6}
    reference: {kind: triangle, amplitude: 0.3, frequency: 0.25}
    sim:
      plant: {c_r90: 0.07, c_l90: -0.03, m90: 0.9, drive_tau: 0.006}   # the hip: the default plant
