# Tiny CPU VAE in two stages, stage 1: the 2D VAE on single frames, the stand-in for the pretrained SD
# VAE Open-Sora starts from. Unlike vae.yaml (width 8, plain L1, which never drew the blocks) it is
# width 16 at full resolution with loss.foreground_weight 10, and single frames at batch 16 pass about
# 3x more frames per second than 9-frame clips at batch 2: the blocks appear by about step 1000
# (bench/README.md §2.13). Stage 2 (vae_clips.yaml) trains the temporal VAE on clips over it.
#   gevrm train vae mini.h5 --recipe recipes/minicalvin/vae_frames.yaml --out runs/mini/vae_frames
#   gevrm train vae mini.h5 --recipe recipes/minicalvin/vae_clips.yaml --init runs/mini/vae_frames --out runs/mini/vae
inherit: vae.yaml
model:
  spatial: {block_out_channels: [16, 16, 16, 16]}
clips: {frames: 1, stride: 1}
loss: {foreground_weight: 10.0}
train: {steps: 1000, batch_size: 16, schedule: cosine, ckpt_every: 250}
