# The smallest robot that still shows a deadlocked CAN service over SocketCAN
# (tests/socketcan/test_socketcan_robot.py, in the project's VM): the bus side
# of models/robot.yaml, the same emulated drive and sonar (and their EDS files),
# and the one service that talks to them, CAN. The MQTT broker carries nothing
# the agent watches here; it is there because the CAN service takes its fault
# triggers over it (candiag/robot/base.py). The full nine-service robot with
# its event channel is tested on the host (tests/test_system_*.py).
name: robot-small

defaults:
  repair:
    stop_delays_s: [0.5, 0.5]
    start_timeout_s: 10
    rate_limit: {burst: 3, interval_s: 300}

buses:
  can0:
    interface: virtual           # the test sets socketcan on its vcan interface
    channel: robot
    bitrate: 500000

brokers:
  mqtt:
    host: 127.0.0.1
    port: 1883

nodes:
  drive:
    node_id: 2
    bus: can0
    eds: ../../models/eds/drive.eds
    heartbeat_ms: 100
    reset: node
    emulate: true
    sdo:
      - {index: 0x1017, subindex: 0, value: 100, size: 2}
  sonar:
    node_id: 3
    bus: can0
    eds: ../../models/eds/sonar.eds
    heartbeat_ms: 100
    reset: node
    emulate: true
    sdo:
      - {index: 0x1017, subindex: 0, value: 100, size: 2}

services:
  CAN:          {run: [python3, -m, candiag.robot, can]}

connections:
  SYNC:         {type: frame, from: CAN, to: [drive, sonar], bus: can0, cob_id: 0x080, inputs: []}
  drive.rpdo1:  {type: frame, from: CAN, to: [drive], bus: can0, cob_id: drive.rpdo1, inputs: []}
  drive.tpdo1:  {type: frame, from: drive, to: [CAN], cob_id: tpdo1, inputs: [SYNC]}
  sonar.tpdo1:  {type: frame, from: sonar, to: [CAN], cob_id: tpdo1, inputs: [SYNC]}

observers:
  can_alive:         {type: alive, service: CAN}
  can_progress:      {type: progress, service: CAN, within_ms: 500}
  sync:              {type: periodic_frame, frame: SYNC, max_gap_ms: 60, min_gap_ms: 5, dlc: 0}
  drive_tpdo1:       {type: conditional_frame, frame: drive.tpdo1, after: SYNC, within_ms: 20, pair: node}
  drive_tpdo1_rate:  {type: periodic_frame, frame: drive.tpdo1, max_gap_ms: 60, min_gap_ms: 10, dlc: 8}
  sonar_tpdo1:       {type: periodic_frame, frame: sonar.tpdo1, max_gap_ms: 60}
  drive_heartbeat:   {type: heartbeat, node: drive, mandatory: true}
  sonar_heartbeat:   {type: heartbeat, node: sonar, mandatory: true}
  drive_emcy:        {type: emcy, node: drive}
  sonar_emcy:        {type: emcy, node: sonar}
  can0_state:        {type: bus_state, bus: can0, max_error_rate: 20, silent_ms: 200}
