# TabularQ hyperparameters in rl-zoo3's format: one section per env id.
# Read by `sb3-incrl train --algo tabular_q --env ENV_ID -conf zoo_configs/tabular_q.yml`
# and by rl-zoo3 itself through `python -m sb3_incrl.zoo train ...` (see docs/configs.md).
#
# Exploration: every section sets both the epsilon-greedy and the softmax parameters; the
# softmax variant of a section is `-params exploration:softmax` (rl-zoo3: "exploration:'softmax'").
# learning_rate: a number in (0, 1] or lin_X (X at the start, 0 at the end). The paper's
# alpha is 0.01; 0.1 learns the mazes in a few hundred thousand steps (-params learning_rate:0.01
# n_timesteps:... for the paper's value).
# env_wrapper / callback: dotted import paths, as rl-zoo3 writes them; classes are never
# evaluated from strings. IncrementalAdapt's strategy objects (sb3_incrl.adapt, docs/adaptation.md)
# are written as an alias (detector: local-route) or as {name: {parameter: value}}; the sections
# below run the paper's scheme (exact test, uniform detector, m-degree neighbourhood).

# The paper's 22 x 22 maze; after the optimal path is learned, cell (13, 10) becomes an
# obstacle (the paper's 1-based (14, 11)) and IncrementalAdapt adapts the Q-table.
sb3_incrl/Maze-v0:
  policy: TabularPolicy
  n_timesteps: 400000
  n_envs: 1
  learning_rate: 0.1
  gamma: 0.95
  exploration: epsilon_greedy
  exploration_fraction: 0.4
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05
  exploration_initial_temperature: 10.0
  exploration_final_temperature: 1.0
  env_wrapper:
    - sb3_incrl.envs.drift.DriftSchedule:
        drifts:
          - {at_timestep: 200000, kind: add_obstacle, cell: [13, 10]}
  callback:
    - sb3_incrl.callbacks.IncrementalAdapt:
        test: exact
        detector: {uniform: {rho: 0.95}}
        update: {neighbourhood: {m: 12, theta: 0.01}}

# The journal version's 12 x 12 maze; cells (7, 4) and (8, 4) become obstacles.
sb3_incrl/SimpleMaze-v0:
  policy: TabularPolicy
  n_timesteps: 60000
  n_envs: 1
  learning_rate: 0.1
  gamma: 0.95
  exploration: epsilon_greedy
  exploration_fraction: 0.4
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05
  exploration_initial_temperature: 10.0
  exploration_final_temperature: 1.0
  env_wrapper:
    - sb3_incrl.envs.drift.DriftSchedule:
        drifts:
          - {at_timestep: 30000, kind: add_obstacle, cell: [7, 4]}
          - {at_timestep: 30000, kind: add_obstacle, cell: [8, 4]}
  callback:
    - sb3_incrl.callbacks.IncrementalAdapt:
        test: exact
        detector: {uniform: {rho: 0.95}}
        update: {neighbourhood: {m: 12, theta: 0.01}}

# gymnasium's FrozenLake-v1 (4 x 4, not slippery: IncrementalAdapt reads a changed reward as a
# drift, so rewards must be deterministic). Holes pay -1 so that a new hole changes a reward;
# at episode 600 cell (2, 2) becomes a hole. ToyTextDrifts gives the env its drift kinds.
FrozenLake-v1:
  policy: TabularPolicy
  n_timesteps: 20000
  learning_rate: 0.1
  gamma: 0.95
  exploration: epsilon_greedy
  exploration_fraction: 0.3
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05
  exploration_initial_temperature: 1.0
  exploration_final_temperature: 0.1
  env_kwargs:
    map_name: 4x4
    is_slippery: false
    reward_schedule: [1, -1, 0]
  env_wrapper:
    - sb3_incrl.envs.toy_text.ToyTextDrifts
    - sb3_incrl.envs.drift.DriftSchedule:
        drifts:
          - {at_episode: 600, kind: add_hole, cell: [2, 2]}
  # rho 0.9: the new hole seals off its 4 pairs, and holes end episodes early, so the
  # detector's coverage tops out at 40 / 44 = 0.909 (0.95 would spend the detector's max_steps).
  callback:
    - sb3_incrl.callbacks.IncrementalAdapt:
        test: exact
        detector: {uniform: {rho: 0.9, max_steps: 20000}}
        update: {neighbourhood: {m: 12}}

# gymnasium's CliffWalking (v1 in gymnasium >= 1.0; v0 is gone). The walk along the cliff
# edge is cut at step 30000: cell (2, 5) becomes cliff. gymnasium sets no time limit on
# CliffWalking, so env_kwargs gives one (gym.make's max_episode_steps).
CliffWalking-v1:
  policy: TabularPolicy
  n_timesteps: 60000
  learning_rate: 0.1
  gamma: 0.95
  exploration: epsilon_greedy
  exploration_fraction: 0.3
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05
  exploration_initial_temperature: 10.0
  exploration_final_temperature: 1.0
  env_kwargs:
    max_episode_steps: 1000
  env_wrapper:
    - sb3_incrl.envs.toy_text.ToyTextDrifts
    - sb3_incrl.envs.drift.DriftSchedule:
        drifts:
          - {at_timestep: 30000, kind: add_cliff, cell: [2, 5]}
  callback:
    - sb3_incrl.callbacks.IncrementalAdapt:
        test: exact
        detector: {uniform: {rho: 0.95}}
        update: {neighbourhood: {m: 12}}

# The project's Kiva-like warehouse (docs/warehouse.md), robot 0 carrying its pod (6, 3) to
# station C; at step 30000 the aisle (8..11, 11) closes for maintenance (17 -> 21 steps).
sb3_incrl/Warehouse-v0:
  policy: TabularPolicy
  n_timesteps: 60000
  n_envs: 1
  learning_rate: 0.1
  gamma: 0.95
  exploration: epsilon_greedy
  exploration_fraction: 0.4
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05
  exploration_initial_temperature: 10.0
  exploration_final_temperature: 1.0
  env_kwargs:
    robot: 0
  env_wrapper:
    - sb3_incrl.envs.drift.DriftSchedule:
        drifts:
          - {at_timestep: 30000, kind: close_aisle, cells: [[8, 11], [9, 11], [10, 11], [11, 11]]}
  callback:
    - sb3_incrl.callbacks.IncrementalAdapt:
        test: exact
        detector: {uniform: {rho: 0.95}}
        update: {neighbourhood: {m: 12, theta: 0.01}}
