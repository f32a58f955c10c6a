# Fine-tune Open-Sora v1.2's video VAE on CALVIN frames (GEVRM §5: the VAE is trained before the DiT;
# the real-robot VAE trains for 30,000 iterations). 256x256, 17-frame micro chunks, bf16.
#   gevrm train vae --recipe recipes/calvin_abc_d/vae.yaml --data calvin_abc.h5 \
#       --init /weights/opensora_vae_v1_2 --out runs/calvin/vae
model:  # Open-Sora v1.2's VideoAutoencoderPipeline (a partial block overrides the tiny CPU default)
  spatial: {block_out_channels: [128, 256, 512, 512], layers_per_block: 2, norm_num_groups: 32}
  temporal: {filters: 128, num_res_blocks: 4, num_groups: 32, causal_norm: false}  # upstream numerics, so released weights fit
  shift: [-0.1, 0.34, 0.27, 0.98]
  scale: [3.85, 2.32, 2.33, 3.06]
clips:
  camera: rgb_static
  frames: 17
  size: 256
  source: episodes
  stride: 8
loss:
  kl_weight: 1.0e-6
  perceptual_weight: 0.0  # set 0.1 and loss.lpips_weights=/weights/lpips to add LPIPS
  latent_weight: 0.0
train:
  steps: 30000
  batch_size: 1
  lr: 1.0e-5
  eps: 1.0e-15
  warmup_steps: 1000
  grad_clip: 1.0
  ema_decay: 0.99
  precision: bf16
  num_workers: 8
  log_every: 10
  ckpt_every: 1000
  seed: 42
