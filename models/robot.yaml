# The paper's RoboCup MSL robot (Steinbauer et al., Fig. 1) as candiag sees it,
# extended to the bus: one CAN bus, two CANopen nodes (a drive and a sonar) that
# the CAN service talks to, and an MQTT broker standing in for the CORBA event
# channel. Schema: docs/model.md.
name: robot

defaults:
  repair:
    # SIGINT, then SIGTERM after 0.5 s, then SIGKILL after 0.5 s more. The
    # paper waited 5 s and 5 s (candiag's default when a model says nothing);
    # these services exit on SIGINT in ~50 ms, so only a hung one waits.
    stop_delays_s: [0.5, 0.5]
    start_timeout_s: 10
    rate_limit: {burst: 3, interval_s: 300}

buses:
  can0:
    interface: virtual           # the demo and tests pick vcan0 or udp_multicast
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
    eds: eds/drive.eds
    heartbeat_ms: 100
    reset: node
    emulate: true
    sdo:
      - {index: 0x1017, subindex: 0, value: 100, size: 2}   # heartbeat period
  sonar:
    node_id: 3
    bus: can0
    eds: eds/sonar.eds
    heartbeat_ms: 100
    reset: node
    emulate: true
    sdo:
      - {index: 0x1017, subindex: 0, value: 100, size: 2}

services:
  # hardware level
  CAN:          {run: [python3, -m, candiag.robot, can]}
  Laser:        {run: [python3, -m, candiag.robot, laser]}
  # continuous level
  Vision:       {run: [python3, -m, candiag.robot, vision]}
  Motion:       {run: [python3, -m, candiag.robot, motion]}
  Sonar:        {run: [python3, -m, candiag.robot, sonar]}
  WorldModel:   {run: [python3, -m, candiag.robot, worldmodel]}
  GoalLocator:  {run: [python3, -m, candiag.robot, goallocator]}
  BehaviorEngine: {run: [python3, -m, candiag.robot, behaviorengine]}
  # top
  Planner:      {run: [python3, -m, candiag.robot, planner]}

connections:
  # --- bus level: frames on can0 ----------------------------------------
  SYNC:         {type: frame, from: CAN, to: [drive, sonar], bus: can0, cob_id: 0x080, inputs: []}
  drive.rpdo1:  {type: frame, from: CAN, to: [drive], bus: can0, cob_id: drive.rpdo1, inputs: []}
  drive.tpdo1:  {type: frame, from: drive, to: [CAN], cob_id: tpdo1, inputs: [SYNC]}
  sonar.tpdo1:  {type: frame, from: sonar, to: [CAN], cob_id: tpdo1, inputs: [SYNC]}
  # --- software level: calls (strong) and events (weak) over mqtt -------
  CAN_1:        {type: call, from: CAN, to: [Sonar], via: mqtt, topic: robot/call/can/sonar, inputs: [sonar.tpdo1]}
  CAN_2:        {type: call, from: CAN, to: [Motion], via: mqtt, topic: robot/call/can/drive, inputs: [drive.tpdo1]}
  MotionDelta:  {type: event, from: Motion, to: [WorldModel, BehaviorEngine], via: mqtt, topic: robot/event/MotionDelta}
  MotionControl: {type: call, from: Motion, to: [BehaviorEngine], via: mqtt, topic: robot/call/motion}
  RangeSensor:  {type: call, from: Sonar, to: [BehaviorEngine], via: mqtt, topic: robot/call/rangesensor}
  LaserScan:    {type: call, from: Laser, to: [GoalLocator], via: mqtt, topic: robot/call/laser}
  ObjectMeasurement: {type: event, from: Vision, to: [WorldModel, GoalLocator], via: mqtt, topic: robot/event/ObjectMeasurement}
  Goal:         {type: call, from: GoalLocator, to: [BehaviorEngine], via: mqtt, topic: robot/call/goal}
  WorldState:   {type: event, from: WorldModel, to: [BehaviorEngine, Planner], via: mqtt, topic: robot/event/WorldState}
  Plan:         {type: event, from: Planner, to: [BehaviorEngine], via: mqtt, topic: robot/event/Plan, inputs: [WorldState]}
  Behavior:     {type: event, from: BehaviorEngine, to: [Planner], via: mqtt, topic: robot/event/Behavior}

observers:
  # --- the paper's four ---------------------------------------------------
  motion_delta:      {type: periodic_event, event: MotionDelta, max_gap_ms: 150}
  world_state:       {type: conditional_event, event: WorldState, after: ObjectMeasurement, within_ms: 200}
  range_sensor_calls: {type: periodic_call, call: RangeSensor, client: BehaviorEngine, max_gap_ms: 300, answer_within_ms: 100}
  motion_threads:    {type: threads, service: Motion, min: 6}
  # --- more of the software level ----------------------------------------
  object_measurement: {type: periodic_event, event: ObjectMeasurement, max_gap_ms: 300}
  plan:              {type: periodic_event, event: Plan, max_gap_ms: 400}
  behavior:          {type: periodic_event, event: Behavior, max_gap_ms: 300}
  motion_calls:      {type: periodic_call, call: MotionControl, client: BehaviorEngine, max_gap_ms: 300, answer_within_ms: 100}
  goal_calls:        {type: periodic_call, call: Goal, client: BehaviorEngine, max_gap_ms: 300, answer_within_ms: 100}
  laser_calls:       {type: periodic_call, call: LaserScan, client: GoalLocator, max_gap_ms: 300, answer_within_ms: 100}
  can_drive_calls:   {type: periodic_call, call: CAN_2, client: Motion, max_gap_ms: 200, answer_within_ms: 100}
  can_sonar_calls:   {type: periodic_call, call: CAN_1, client: Sonar, max_gap_ms: 300, answer_within_ms: 100}
  # --- processes -------------------------------------------------------------
  can_alive:         {type: alive, service: CAN}
  laser_alive:       {type: alive, service: Laser}
  vision_alive:      {type: alive, service: Vision}
  motion_alive:      {type: alive, service: Motion}
  sonar_alive:       {type: alive, service: Sonar}
  worldmodel_alive:  {type: alive, service: WorldModel}
  goallocator_alive: {type: alive, service: GoalLocator}
  behavior_alive:    {type: alive, service: BehaviorEngine}
  planner_alive:     {type: alive, service: Planner}
  can_progress:      {type: progress, service: CAN, within_ms: 500}
  motion_progress:   {type: progress, service: Motion, within_ms: 500}
  # --- bus level ---------------------------------------------------------------
  sync:              {type: periodic_frame, frame: SYNC, max_gap_ms: 60, min_gap_ms: 5, dlc: 0}
  drive_tpdo1:       {type: conditional_frame, frame: drive.tpdo1, after: SYNC, within_ms: 20, pair: node}
  drive_tpdo1_rate:  {type: periodic_frame, frame: drive.tpdo1, max_gap_ms: 60, min_gap_ms: 10, dlc: 8}
  sonar_tpdo1:       {type: periodic_frame, frame: sonar.tpdo1, max_gap_ms: 60}
  drive_heartbeat:   {type: heartbeat, node: drive, mandatory: true}
  sonar_heartbeat:   {type: heartbeat, node: sonar, mandatory: true}
  drive_emcy:        {type: emcy, node: drive}
  sonar_emcy:        {type: emcy, node: sonar}
  can0_state:        {type: bus_state, bus: can0, max_error_rate: 20, silent_ms: 200}
