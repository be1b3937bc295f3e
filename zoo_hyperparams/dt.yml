# rl-zoo3 hyperparameters of DT (Decision Transformer, Chen et al. 2021: GPT blocks, no refiner,
# MSE action loss), the DRDT3 paper's "GPT-2 only" baseline, keyed by Gymnasium env id. Train with
#   python -m sb3_drdt3.train --algo dt --env Hopper-v5 -conf zoo_hyperparams/dt.yml -f logs/
#
# Same budget and sizes as drdt3.yml so that the comparison changes the model only: lr 3e-4,
# batch 2048, context K=6, embed 128, one GPT block, L2 action loss, 50 x 2000 gradient steps.
# (The original DT used K=20, 3 layers, lr 1e-4, batch 64.)
# n_timesteps counts GRADIENT STEPS (offline training takes no env steps), as do --eval-freq and
# --save-freq. `dataset` names a Minari id (downloaded once with `minari download <id>`, or built
# locally); every key that is not an rl-zoo key is a DT constructor argument.
# Wrappers: DT adds the reward feedback its policy needs (sb3_drdt3.wrappers.VecRewardFeedback)
# to its own env and EvalCallback envs itself (never twice); as vec_env_wrapper it also wraps the
# env of rl-zoo's enjoy (sb3_drdt3.enjoy adds it in any case).
# Do not add `normalize` or `frame_stack`: the policy normalises with the dataset's statistics and
# keeps its own K-step context (sb3_drdt3.zoo refuses both). n_envs is ignored (forced to 1).
# `-optimize` searches learning_rate, batch_size, context_len, embed_dim and rtg_scale_factor
# (see sb3_drdt3.zoo.DEFAULT_SEARCH_SPACE); an entry may narrow it with
# `search_space: {batch_size: [512, 1024], rtg_scale_factor: null, ...}`.

Hopper-v5: &mujoco
  n_timesteps: 100000  # 50 epochs x 2000 gradient steps
  policy: MlpSeqPolicy
  # Minari's mujoco/*-v0 sets were collected on the Gymnasium v5 envs (1000-step episodes), so no
  # env_kwargs; compare with minari.load_dataset(id).spec.env_spec if in doubt.
  dataset: mujoco/hopper/medium-v0
  learning_rate: 3.0e-4
  batch_size: 2048
  context_len: 6
  dt3_loss: l2
  refiner: null
  # The paper's rule: target = rtg_scale_factor (eta) x the best dataset return (DT's fixed targets,
  # 3600 / 5000 / 12000, ask for far more than medium-replay data reaches; benchmarks/README.md).
  target_return: null
  rtg_scale_factor: 1.0
  return_scale: 1000.0  # returns-to-go / 1000 inside the network (DT convention for MuJoCo)
  warmup_steps: 10000
  weight_decay: 1.0e-4
  max_grad_norm: 0.25
  # precision: bf16 with compile: true trained DRDT3 1.7x (batch 256) / 2.0x (2048) faster per step than fp32 eager on an AMX CPU
  # (benchmarks/results/train_speed.md; DT3 1.6x / 1.8x, DT 1.3x / 1.5x; GPUs untested), the compile (about a minute, needs a
  # C++ compiler) paying off after 100-1000 steps: set both for long runs. fp32 eager is the library default (README, Usage);
  # a machine without fast bf16 warns and uses fp32.
  precision: fp32
  compile: false
  policy_kwargs:
    embed_dim: 128
    n_layers: 1
    # multi-head attention (the paper); 4 heads chosen by benchmarks/study.py --grid heads (README)
    n_heads: 4
    sequence_model: gpt
    dropout: 0.1
  vec_env_wrapper: sb3_drdt3.wrappers.VecRewardFeedback

Walker2d-v5:
  <<: *mujoco
  dataset: mujoco/walker2d/medium-v0

HalfCheetah-v5:
  <<: *mujoco
  dataset: mujoco/halfcheetah/medium-v0

Ant-v5:
  <<: *mujoco
  dataset: mujoco/ant/medium-v0

Humanoid-v5:
  <<: *mujoco
  dataset: mujoco/humanoid/medium-v0

AntMaze_UMaze-v4:
  <<: *mujoco
  policy: MultiInputSeqPolicy  # Dict observations (observation, achieved_goal, desired_goal)
  dataset: D4RL/antmaze/umaze-v1
  # Minari's AntMaze sets are continuing tasks (continuing_task: true, reset_target: false, in the
  # eval spec too): an episode does not end at the goal; the reward is 1 on every step the ant is
  # within 0.45 of it, until the 700-step time limit, so dataset returns are in the hundreds (about
  # 450-630 on average). CORL's DT antmaze config (target 1.0, reward_scale 1.0) is for D4RL's eval
  # env, which ends the episode at the goal (returns 0 or 1): here a target of 1.0 would ask for a
  # tiny fraction of what the data achieves, and unscaled returns-to-go would enter the network in
  # the hundreds.
  target_return: null  # the paper's rule: target = rtg_scale_factor (eta) * best dataset return
  # eta 1: a return is at most 700 (one reward per step), so little above the best episode is reachable.
  rtg_scale_factor: 1.0
  # Returns-to-go / 100 are 0-7 inside the network (7 = the 700-step cap), the range DT's / 1000 gives
  # MuJoCo returns (hopper's target 3.6 ... halfcheetah's 12).
  return_scale: 100.0
  # Env kwargs and episode length from the dataset's own env_spec / eval_env_spec (sb3_drdt3.zoo);
  # env_kwargs / eval_env_kwargs below are the fallback (with a printed note) when the dataset is
  # not in the local store.
  env_from_dataset: true
  # Evaluation maze. Minari's eval_env_spec for umaze is D4RL's "eval" maze (the data's maze turned
  # by 180 degrees: walls, start and goal mirrored), a generalisation test (Minari issue #304).
  # D4RL's and CORL's published antmaze-umaze numbers, which the DT literature compares with,
  # evaluate on the maze the data was collected in, so that is the default here: `data`. Set
  # `eval_maze: eval_spec` (or -params eval_maze:"'eval_spec'") for Minari's eval maze; the run's
  # config.yml records which one (eval_maze, eval_env_kwargs, dataset_envs). Minari measured the
  # dataset's reference scores (waypoint expert / random policy, 100 episodes) in the eval maze; by
  # its symmetry they hold for the data's maze too.
  eval_maze: data
  # Fallback copy of the dataset's env spec, from the script that built it (Farama
  # minari-dataset-generation-scripts, scripts/antmaze/create_antmaze_dataset.py, "antmaze-umaze-v1"):
  # AntMaze_UMaze-v4 (700-step episodes, reward_type sparse) with this map.
  env_kwargs:
    maze_map: [[1, 1, 1, 1, 1], [1, "g", 0, 0, 1], [1, 1, 1, 0, 1], [1, "r", 0, 0, 1], [1, 1, 1, 1, 1]]
    continuing_task: true
    reset_target: false
  # Fallback copy of the dataset's eval_env_spec (same script: EVAL_ENV_MAPS["umaze"]); used with
  # eval_maze: eval_spec only.
  eval_env_kwargs:
    maze_map: [[1, 1, 1, 1, 1], [1, 0, 0, "r", 1], [1, 0, 1, 1, 1], [1, 0, 0, "g", 1], [1, 1, 1, 1, 1]]
    continuing_task: true
    reset_target: false

AdroitHandPen-v1:
  <<: *mujoco
  dataset: D4RL/pen/human-v2
  # Minari's pen v2 sets (scripts/adroit/recreate_adroit_pen.py) have 200-step episodes (human,
  # cloned and expert); D4RL's pen-*-v1 had 100. D4RL's reference scores (96.262 / 3076.833) and
  # CORL's DT target 3100 are for 100-step episodes, so neither is used: the target follows the
  # dataset (the paper's rule) and normalised scores use the dataset's own reference scores when its
  # metadata has them (else raw returns, with a printed note).
  target_return: null  # eta * best dataset return
  rtg_scale_factor: 1.0
  return_scale: 1000.0  # up to ~61 per step (two orientation bonuses) over 200 steps: / 1000 as for MuJoCo
  env_from_dataset: true  # episode length from the dataset's env_spec
  env_kwargs:
    max_episode_steps: 200  # fallback: the generation script's length (also the registered env's)

AdroitHandDoor-v1:
  <<: *mujoco
  dataset: D4RL/door/human-v2
  # Minari's door v2 sets (scripts/adroit/recreate_adroit_door.py) were recorded with 300-step
  # episodes for human and cloned (the human demos last about 250-300 steps) and 200 for expert; the
  # registered env truncates at 200, so the env takes the dataset's max_episode_steps. CORL's target
  # 2900 and D4RL's reference scores (-56.512 / 2880.569) are for D4RL's 200-step episodes and D4RL's
  # reward, so neither is used (target: the paper's rule; scores: the dataset's metadata).
  # Reward sign: in the installed gymnasium-robotics (1.4.2) the door reward ADDS 0.1 * |palm - handle|
  # where D4RL subtracts it (newer releases restore D4RL's sign), so its returns differ from D4RL's by
  # 0.2 * that distance per step (the installed reward pays the hand for staying away from the handle).
  # The dataset's rewards are those of the gymnasium-robotics that recreated it; compare returns with
  # D4RL's only after checking which sign both used.
  target_return: null  # eta * best dataset return
  rtg_scale_factor: 1.0
  return_scale: 1000.0  # up to ~20 per step (door bonuses) over 300 steps: / 1000 as for MuJoCo
  env_from_dataset: true  # episode length from the dataset's env_spec
  env_kwargs:
    max_episode_steps: 300  # fallback: the script's human/cloned length (expert sets: 200)
