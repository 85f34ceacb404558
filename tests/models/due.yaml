# The observers of tests/test_observer_due.py besides the robot's: abs.dbc
# (tests/data) on one bus with an observer of each signal type, and a node
# its master guards (CiA 301 node guarding) on another
name: due
buses:
  can0: {interface: virtual, channel: c, dbc: ../data/abs.dbc}
  can1: {interface: virtual, channel: d}
services: {CAN: {backend: observe}}
nodes: {drive: {node_id: 2, bus: can1, guarded_by: CAN, guard_ms: 50, life_factor: 3}}
observers:
  wheel_range: {type: signal_range, frame: can0.BREMSE_33, signal: whlspeed_FL, max: 60}
  yaw_stuck: {type: signal_change, frame: can0.MM5_10_TX1, signal: Yaw_Rate, within_ms: 80}
  brake_count: {type: message_counter, frame: can0.BREMSE_53, signal: Bremse_53_cnt}
  sw_pages: {type: message_counter, frame: can0.BREMSE_52}
  drive_guard: {type: node_guard, node: drive, states: [operational, pre_operational]}
