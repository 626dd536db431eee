# zumo_emulator: one Zumo 32U4 on the 1.10 m ring, undisturbed.
# Fields and units: EmulatorConfig in plant/src/robots/emulator.rs.
seed: 1
listen_address: 127.0.0.1
robots:
  - {id: 1, port: 47001, start_m: 0.0}
