# A space for `platoon tune`: PERL's learner on the paper's four tests with the reference
# code's model, 24 configurations of a Latin hypercube. Needs the paper's sample
# trajectories (see params/paper), from the folder given by --data or PLATOON_DATA:
#   platoon tune params/tune/paper_tests_learner.yaml --seeds 2 --data DIR
# The keys are described in params/tune/mpc_weights.yaml.
base: [params/reference_code.yaml]
scenarios:
  - params/paper/scenario1_affine.yaml
  - params/paper/scenario1_quadratic.yaml
  - params/paper/scenario2_affine.yaml
  - params/paper/scenario2_quadratic.yaml
controller: perl
search:
  method: lhs
  budget: 24
  seed: 1
parameters:
  residual_learner_node.retrain_every_steps: {min: 5, max: 40, integer: true}
  residual_learner_node.window_samples: [100, 200, 400]
  residual_learner_node.net.learning_rate: {min: 3.0e-4, max: 3.0e-3, log: true}
objective: cae_p + 10 * cae_v
constraints:
  - max_e_p < 10
