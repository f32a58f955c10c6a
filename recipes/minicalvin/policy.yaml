# Tiny CPU recipe: a small goal-guided diffusion policy (ResNet 2 stages x 1 block, width 16) with
# state alignment, trained on the embedded mini-CALVIN renders at 64 px in minutes.
#   gevrm train policy --recipe recipes/minicalvin/policy.yaml --data mini.h5 --out runs/mini/policy
# Ablations: --set model.sa_lambda=0 (no SA), --set model.kind=mlp (Table 7 "MLP").
model:
  kind: diffusion
  encoder: {depths: [1, 1], base_width: 16, groups: 4, act: swish, add_spatial_coordinates: true, input_norm: bridge}
  shared_encoder: false
  alignment: {num_prototypes: 64, temperature: 0.1, sinkhorn_eps: 0.05, sinkhorn_iters: 3, freeze_prototypes_steps: 50, queue_length: 0}
  sa_lambda: 1.0
  score: {diffusion_steps: 20, beta_schedule: cosine, time_dim: 32, num_blocks: 2, hidden_dim: 128, dropout: 0.1, use_layer_norm: true, clip_sample: 2.0}
  action_dim: 7
  horizon: 4
  image_size: 64
  action_norm: none
  gripper_index: 6
  gripper_binarize: true
dataset:
  camera: rgb_static
  action_key: rel_actions
  goal: {mode: uniform, min_offset: 1, max_offset: 20}
  lang_only: false
  augment: {enabled: true}
train:
  steps: 2000
  batch_size: 32
  lr: 1.0e-3
  warmup_steps: 100
  schedule: cosine
  grad_clip: null
  ema_decay: 0.99
  log_every: 25
  ckpt_every: 500
