# The paper's test "Scenario 1: the IDM-generated leader trajectory, quadratic actuator error" (Table 2).
# A scenario file: it sets the reference and the error model only. Apply it after the model,
# from the repository root, e.g.
#   platoon run --params params/reference_code.yaml --params params/paper/scenario1_quadratic.yaml --controller perl
# `platoon paper-table` runs all four with physics, NN and PERL over several seeds.
# The reference is the paper's published sample (not part of this repository); elsewhere:
#   --set 'sim_node.scenario.reference_csv="/path/to/IDM_trajectory_1.csv"'
sim_node:
  ros__parameters:
    scenario:
      reference_csv: ../shared/data/perl_reference/IDM_trajectory_1.csv
    sim:
      error_model:
        kind: quadratic
