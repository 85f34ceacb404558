# The observers of tests/test_observer_due.py besides the robot's: abs.dbc
# (tests/data) on one bus with an observer of each signal type, a node
# its master guards (CiA 301 node guarding) on another, bounds that the
# test's samples cross both ways, and a staleness shorter than the window
name: due
buses:
  can0: {interface: virtual, channel: c, dbc: ../data/abs.dbc}
  can1: {interface: virtual, channel: d}
services: {CAN: {backend: observe}}
connections:
  cmd: {type: frame, from: CAN, to: [drive], bus: can1, cob_id: 0x201}
  status: {type: frame, from: drive, to: [CAN], bus: can1, cob_id: 0x181, inputs: [cmd]}
nodes: {drive: {node_id: 2, bus: can1, guarded_by: CAN, guard_ms: 50, life_factor: 3}}
observers:
  wheel_range: {type: signal_range, frame: can0.BREMSE_33, signal: whlspeed_FL, max: 60}
  yaw_stuck: {type: signal_change, frame: can0.MM5_10_TX1, signal: Yaw_Rate, within_ms: 80}
  brake_count: {type: message_counter, frame: can0.BREMSE_53, signal: Bremse_53_cnt}
  sw_pages: {type: message_counter, frame: can0.BREMSE_52}
  drive_guard: {type: node_guard, node: drive, states: [operational, pre_operational]}
  can_threads: {type: threads, service: CAN, min: 3}
  can_memory: {type: memory, service: CAN, max_mb: 100}
  status_after_cmd: {type: conditional_frame, frame: status, after: cmd, within_ms: 40, stale_ms: 15}
