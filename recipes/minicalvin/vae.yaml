# Tiny CPU recipe: a small video VAE that learns the embedded mini-CALVIN renders in minutes.
#   gevrm train vae --recipe recipes/minicalvin/vae.yaml --data mini.h5 --out runs/mini/vae
# From scratch the tiny VAE collapses to the mean frame (decoder ignores its latents) unless:
#  - scaling_factor 1.0: 0.18215 is the SD VAE's latent std; a fresh VAE's latents have std ~0.2, so
#    x0.18215 feeds the temporal VAE ~0.04-sized inputs and its errors come back x5.5;
#  - logvar_init -6: the default init gives posterior std 1 vs latent means of std ~0.2 (noise 5x signal);
#  - spatial_weight: a direct per-frame loss on the 2D VAE (Open-Sora starts from a pretrained 2D VAE);
#  - latent_weight: the temporal VAE reproduces the spatial latents (Open-Sora VAE stage 1).
# bench/bench_planner_learning.py measures it against the old settings.
model:
  spatial: {block_out_channels: [8, 8, 16, 16], layers_per_block: 1, norm_num_groups: 4, micro_batch_size: null,
            scaling_factor: 1.0}
  temporal: {filters: 8, num_res_blocks: 1, num_groups: 4, causal_norm: true}  # exactly causal (trained from scratch)
  shift: [0.0, 0.0, 0.0, 0.0]
  scale: [1.0, 1.0, 1.0, 1.0]
clips:
  camera: rgb_static
  frames: 9  # short clips keep CPU steps cheap; the causal VAE then encodes 17/51-frame clips too
  size: 64
  source: episodes
  stride: 4
logvar_init: -6.0
loss:
  kl_weight: 1.0e-6
  sample_posterior: true
  spatial_weight: 1.0
  latent_weight: 1.0
train:
  steps: 500  # about 5 minutes on 2 CPU cores
  batch_size: 2
  lr: 3.0e-3
  warmup_steps: 50
  grad_clip: 1.0
  eps: 1.0e-8
  ema_decay: null  # the VAE is used from its raw weights
  log_every: 25
  ckpt_every: 200
