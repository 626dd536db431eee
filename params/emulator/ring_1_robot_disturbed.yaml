# zumo_emulator: the robot of ring_1_robot.yaml with the disturbances of stage 2: a rough
# arc of the ring, a payload after 60 s and a battery drop after 120 s.
# Fields and units: EmulatorConfig in plant/src/robots/emulator.rs.
seed: 1
listen_address: 127.0.0.1
robots:
  - {id: 1, port: 47001, start_m: 0.0}
disturbances:
  - {kind: friction_patch, start_m: 2.0, end_m: 3.5, factor: 2.0}
  - {kind: payload, at_s: 60.0, extra_kg: 0.2}
  - {kind: battery_drop, at_s: 120.0, drop_v: 0.8}
