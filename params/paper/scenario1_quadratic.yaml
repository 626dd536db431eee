# The paper's test "Scenario 1: the IDM-generated leader trajectory, quadratic actuator error" (Table 2).
# A scenario file: it sets the reference and the error model only. Apply it after the model,
# from any folder, e.g.
#   platoon run --params params/reference_code.yaml --params params/paper/scenario1_quadratic.yaml --controller perl
# `platoon paper-table` runs all four with physics, NN and PERL over several seeds.
# The reference is the paper's published sample trajectory, not part of this repository: it
# is in the paper's public repository (https://github.com/CATS-Lab/AV-Control-PERL_Platooning,
# folder data/). Point `--data DIR` or PLATOON_DATA at the folder that holds it.
sim_node:
  ros__parameters:
    scenario:
      reference_csv: IDM_trajectory_1.csv
    sim:
      error_model:
        kind: quadratic
