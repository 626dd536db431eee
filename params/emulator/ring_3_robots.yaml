# zumo_emulator: three Zumo 32U4 robots 0.3 m apart on the 1.10 m ring, undisturbed.
# Fields and units: EmulatorConfig in plant/src/robots/emulator.rs.
seed: 1
listen_address: 127.0.0.1
robots:
  - {id: 1, port: 47001, start_m: 0.6}
  - {id: 2, port: 47002, start_m: 0.3}
  - {id: 3, port: 47003, start_m: 0.0}
