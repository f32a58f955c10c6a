# Tiny CPU recipe: a small goal-guided diffusion policy (ResNet 2 stages x 1 block, width 16) with
# state alignment, trained on expert chains of the embedded benchmark at 64 px (`gevrm collect --mode
# chains`; 2000 steps: about 9 min on one torch thread).
#   gevrm train policy --recipe recipes/minicalvin/policy.yaml --data mini.h5 --out runs/mini/policy
# Ablations: --set model.sa_lambda=0 (no SA), --set model.kind=mlp (Table 7 "MLP").
# Measure it: python bench/bench_policy_learning.py --out /tmp/bpl (held-out error vs the mean action).
#
# Deviations from the paper/jaxrl_m, each needed for a ~1000-step CPU run (measured on 1.3k frames of
# scene-D expert play, 400 steps; ratio = held-in first-action MAE / mean-action MAE, lower is better):
# - encoder.pooling: spatial_softmax instead of global average pooling. With a 2-stage width-16
#   encoder at 64 px the averaged features of different frames had cosine similarity 0.9998: the
#   score network could not tell frames apart (ratio 2.85, gripper at chance). Spatial-softmax
#   keypoints (where each channel fires) give cosine 0.28-0.34 between frames.
# - score.noise_samples: 8 noise draws per image encoding (jaxrl_m: 1): bc loss 1.46 -> 0.69 at 400 steps
#   for the same encoder cost.
# - score.clip_target: x0 (clip the predicted clean chunk, DDPM posterior) instead of clipping x_k
#   after every step: ratio 1.42 -> 1.22 with the same weights.
# - score.dropout 0 (paper 0.1): nothing to regularise against in 1000 steps.
# - lr 1e-3 with 100 warm-up steps and EMA 0.99 (paper: 3e-4, 2000 warm-up, EMA 0.998 -- longer than
#   the whole run).
# - model.lowdim [robot_obs, robot_delta]: proprioception and the arm's last move (paper: the image
#   only). Relative actions accumulate on a target pose the image does not show (the arm lags it by
#   12 mm on average); the last move exposes that lag.
# - dataset.goal last + lang_only: the goal is the language window's last frame, which is what the
#   closed loop shows (goal_select=final: the subtask's final expert frame, or the planner's last
#   generated frame, 48 steps ahead). With goals 1 step ahead (Algorithm 1 literally, 64 px) the goal
#   differs from the current frame by 1.1/255 on average: no signal.
model:
  kind: diffusion
  encoder: {depths: [1, 1], base_width: 16, groups: 4, act: swish, add_spatial_coordinates: true, input_norm: bridge, pooling: spatial_softmax}
  shared_encoder: false
  alignment: {num_prototypes: 64, temperature: 0.1, sinkhorn_eps: 0.05, sinkhorn_iters: 3, freeze_prototypes_steps: 50, queue_length: 0}
  sa_lambda: 1.0
  score: {diffusion_steps: 20, beta_schedule: cosine, time_dim: 32, num_blocks: 2, hidden_dim: 128, dropout: 0.0, use_layer_norm: true, clip_sample: 1.0, clip_target: x0, noise_samples: 8}
  action_dim: 7
  horizon: 4
  image_size: 64
  action_norm: none
  gripper_index: 6
  gripper_binarize: true
  lowdim: [robot_obs, robot_delta]
dataset:
  camera: rgb_static
  action_key: rel_actions
  goal: {mode: last}
  lang_only: true
  augment: {enabled: true}
train:
  steps: 2000
  batch_size: 32
  lr: 1.0e-3
  warmup_steps: 100
  schedule: cosine
  grad_clip: null
  ema_decay: 0.99
  log_every: 100
  ckpt_every: 500
