# GEVRM goal-guided policy on CALVIN ABC→D (paper appendix "Goal-guided policy training
# hyperparameters"; constants of jaxrl_m gc_ddpm_bc as used by SuSIE's CALVIN policy):
# ResNet-34 (GroupNorm, swish, coordinate channels, avg pool 512) for f_ψ and f_ψ', 3000 prototypes,
# τ 0.1, DDPM cosine 20 steps, MLP-ResNet 3 x 256 with dropout 0.1 and LayerNorm, chunks of 4,
# Adam lr 3e-4, 2000 warm-up steps then cosine decay over 2e6 steps, batch 256, EMA 0.998.
#   gevrm train policy --recipe recipes/calvin_abc_d/policy.yaml --data calvin_abc.h5 --out runs/abc_d/policy
#   torchrun --nproc_per_node 8 -m gevrm_cli train policy --recipe recipes/calvin_abc_d/policy.yaml --data calvin_abc.h5
# train.global_batch_size 256 is the paper's batch over all processes: each of 8 processes takes 32
# (train.batch_size is per process and is derived; a count that does not divide 256 is refused).
model:
  kind: diffusion
  encoder: {depths: [3, 4, 6, 3], base_width: 64, groups: 4, act: swish, add_spatial_coordinates: true, input_norm: bridge}
  shared_encoder: false
  # Sinkhorn on the global batch (all ranks gathered) plus SwAV's small-batch queue of 3840 embeddings
  # (15 x 256), used from SwAV's epoch 15 (15 x 313 steps): with 3000 prototypes a batch of 256 alone
  # gives near-uniform targets.
  alignment: {num_prototypes: 3000, temperature: 0.1, sinkhorn_eps: 0.05, sinkhorn_iters: 3, freeze_prototypes_steps: 313,
              queue_length: 3840, queue_start_step: 4695, gather: true}
  sa_lambda: 1.0
  score: {diffusion_steps: 20, beta_schedule: cosine, time_dim: 32, num_blocks: 3, hidden_dim: 256, dropout: 0.1, use_layer_norm: true, clip_sample: 2.0}
  action_dim: 7
  horizon: 4
  image_size: 200
  action_norm: none
  gripper_index: 6
  gripper_binarize: true
dataset:
  camera: rgb_static
  action_key: rel_actions
  goal: {mode: uniform, min_offset: 0, max_offset: 23}   # SuSIE CALVIN delta_goals [0, 24)
  lang_only: false
  scenes: [A, B, C]
  augment: {enabled: true, crop_scale: [0.8, 1.0], crop_ratio: [0.9, 1.1], brightness: 0.2, contrast: [0.8, 1.2], saturation: [0.8, 1.2], hue: 0.1}
train:
  steps: 2000000
  global_batch_size: 256  # per process: 256 / (processes x grad_accum)
  lr: 3.0e-4
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0
  warmup_steps: 2000
  schedule: cosine
  min_lr: 0.0
  grad_clip: null
  ema_decay: 0.998
  precision: bf16
  num_workers: 8
  log_every: 100
  ckpt_every: 2000
  seed: 42
