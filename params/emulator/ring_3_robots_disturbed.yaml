# zumo_emulator: the three robots of ring_3_robots.yaml with the disturbances of stage 2.
# A rough arc of the ring (twice the friction), a payload on robot 2 after 60 s and a battery drop on every
# robot after 120 s. Fields and units: EmulatorConfig in plant/src/robots/emulator.rs.
seed: 1
listen_address: 127.0.0.1
robots:
  - {id: 1, port: 47001, start_m: 0.6}
  - {id: 2, port: 47002, start_m: 0.3}
  - {id: 3, port: 47003, start_m: 0.0}
disturbances:
  - {kind: friction_patch, start_m: 2.0, end_m: 3.5, factor: 2.0}
  - {kind: payload, at_s: 60.0, extra_kg: 0.2, robot: 2}
  - {kind: battery_drop, at_s: 120.0, drop_v: 0.8}
