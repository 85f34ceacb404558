# abs.dbc (tests/data) on one bus, with an observer of each signal type:
# the models of tests/test_observer_due.py besides the robot
name: abs
buses: {can0: {interface: virtual, channel: c, dbc: ../data/abs.dbc}}
observers:
  wheel_range: {type: signal_range, frame: can0.BREMSE_33, signal: whlspeed_FL, max: 60}
  yaw_stuck: {type: signal_change, frame: can0.MM5_10_TX1, signal: Yaw_Rate, within_ms: 80}
  brake_count: {type: message_counter, frame: can0.BREMSE_53, signal: Bremse_53_cnt}
  sw_pages: {type: message_counter, frame: can0.BREMSE_52}
