# Fine-tune Open-Sora v1.2's video VAE on CALVIN frames (GEVRM §5: the VAE is trained before the DiT;
# the real-robot VAE trains for 30,000 iterations). 256x256, 17-frame micro chunks, bf16.
#   gevrm train vae --recipe recipes/calvin_abc_d/vae.yaml --data calvin_abc.h5 \
#       --init /weights/opensora_vae_v1_2 --out runs/calvin/vae
model:
  temporal: {causal_norm: false}  # upstream numerics, so released weights fit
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
