# Tiny CPU recipe: a small video VAE that learns the embedded mini-CALVIN renders in minutes.
#   gevrm train vae --recipe recipes/minicalvin/vae.yaml --data mini.h5 --out runs/mini/vae
model:
  spatial: {block_out_channels: [8, 8, 16, 16], layers_per_block: 1, norm_num_groups: 4, micro_batch_size: null}
  temporal: {filters: 8, num_res_blocks: 1, num_groups: 4}
  shift: [0.0, 0.0, 0.0, 0.0]
  scale: [1.0, 1.0, 1.0, 1.0]
clips:
  camera: rgb_static
  frames: 9  # short clips keep CPU steps cheap; the causal VAE then encodes 17/51-frame clips too
  size: 64
  source: episodes
  stride: 4
loss:
  kl_weight: 1.0e-6
  sample_posterior: true
train:
  steps: 600
  batch_size: 2
  lr: 5.0e-4
  warmup_steps: 50
  grad_clip: 1.0
  log_every: 25
  ckpt_every: 200
