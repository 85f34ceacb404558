name: bad
colour: blue
buses:
  can0: {interface: virtual, channel: x, bitrate: fast}
brokers:
  mqtt: {}
services:
  A: {run: [python3, a.py], prior: 2}
  B: {run: "python3 b.py"}
  C: {backend: systemd}
  A: {run: [x]}
nodes:
  drive: {node_id: 200, bus: can0, heartbeat_ms: 100}
  sonar: {node_id: 3, bus: can1, heartbeat_ms: 100}
  arm: {node_id: 4, bus: can0}
  arm2: {node_id: 4, bus: can0, heartbeat_ms: 50}
connections:
  x1: {type: call, from: A, to: [B], via: mqtt}
  x2: {type: call, from: B, to: [A], via: mqtt}
  x3: {type: event, from: Z, to: [A, Q]}
  x4: {type: frame, from: A, to: [B], bus: can0, cob_id: 0x184}
  x5: {type: frame, from: arm, to: [A], cob_id: rpdo1}
  x6: {type: frame, from: A, cob_id: 0x900}
  x7: {type: telepathy, from: A}
  x8: {type: event, from: A, to: [B], inputs: [x9]}
observers:
  o1: {type: periodic_event, event: x1, max_gap_ms: 100}
  o2: {type: periodic_event, event: nope, max_gap_ms: -5}
  o3: {type: heartbeat, node: arm2, consumer_ms: 40}
  o4: {type: threads, service: drive, min: 0}
  o5: {type: periodic_call, call: x1, client: A, max_gap_ms: 100}
  o6: {type: bogus}
  o7: {type: alive, service: A, extra_key: 1}
  o8: {type: periodic_frame, frame: x4, max_gap_ms: 10, min_gap_ms: 20}
  o9: {type: heartbeat, node: arm}
