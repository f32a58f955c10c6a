# Privileged-state behaviour cloning: the sanity baseline of the embedded benchmark (no images).
# An MLP-ResNet (3 blocks, width 256) regresses the 4-step action chunk from robot_obs (15), the arm's
# last move robot_delta (7), scene_obs (24), target_offset (where the instructed block is from the TCP,
# 4) and the task one-hot (34, read from the instruction at evaluation). If this baseline does not solve
# tasks, no visual policy will: check data and loop first.
#   gevrm train policy chains_a.h5 --recipe recipes/minicalvin/policy_state.yaml --out runs/state
# Measured (README "What the policies need"): the demo's 90 chains of scene A, 3000 steps, evaluated with
# temporal ensembling (ensemble: 0.1 in the eval recipe's policy block), 50 chains: first subtask 40/50
# (80 %); without target_offset 27/50, closing the gripper 2-15 cm from the block it should grasp.
model:
  kind: state
  lowdim: [robot_obs, robot_delta, scene_obs, target_offset, task]
  score: {num_blocks: 3, hidden_dim: 256, dropout: 0.0, use_layer_norm: true, clip_sample: 1.0}
  horizon: 4
  image_size: 64
  action_norm: none
  gripper_index: 6
  gripper_binarize: true
dataset:
  camera: rgb_static
  action_key: rel_actions
  goal: {mode: last}
  lang_only: true
  augment: {enabled: false}
train:
  steps: 3000
  batch_size: 64
  lr: 1.0e-3
  warmup_steps: 100
  schedule: cosine
  grad_clip: null
  ema_decay: 0.99
  log_every: 100
  ckpt_every: 1000
