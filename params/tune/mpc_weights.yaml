# A space for `platoon tune`: the MPC's position and speed weights of PERL on the built-in
# scenario (no external data), a 3 x 3 grid. Run from the repository root:
#   platoon tune params/tune/mpc_weights.yaml --seeds 3
# Every key:
#   base:        parameter files of the model, applied first (default: none, the paper's
#                equations).
#   scenarios:   scenario parameter files, each applied after base; every configuration runs
#                on each (default: none, the built-in IDM scenario).
#   controller:  physics | nn | perl (default perl).
#   search:      method grid | random | lhs (default grid); budget: the number of
#                configurations for random and lhs, the most a grid may have; seed: of the
#                draws (default 1).
#   parameters:  NODE.KEY of sim_node, platoon_mpc_node or residual_learner_node, each a list
#                of values or a range {min, max, steps?, log?, integer?}. A grid takes a list
#                or `steps` points of a range (evenly spaced, or in log space with log: true);
#                random and lhs draw from the whole range (or from its steps' points).
#   objective:   minimized; an expression over cae_p, cae_v, max_e_p, max_e_v, mse_p, mse_v,
#                fallbacks. Over a configuration's runs (scenarios x seeds) cae and mse are
#                means, max_e the largest, fallbacks the total.
#   constraints: expressions that must hold (e.g. max_e_p < 5); a configuration breaking one
#                is ranked after every one that holds them all.
controller: perl
search:
  method: grid
parameters:
  platoon_mpc_node.weights.position: {min: 0.03, max: 0.3, steps: 3, log: true}
  platoon_mpc_node.weights.speed: [0.5, 1.0, 2.0]
objective: cae_p + 10 * cae_v
constraints:
  - max_e_p < 5
  - fallbacks == 0
