# Tiny CPU VAE in two stages, stage 2: the temporal VAE on 9-frame clips over the frozen 2D VAE of
# stage 1 (vae_frames.yaml; pass it as --init), as Open-Sora's VAE trains over a frozen SD VAE.
#   gevrm train vae mini.h5 --recipe recipes/minicalvin/vae_clips.yaml --init runs/mini/vae_frames --out runs/mini/vae
inherit: vae_frames.yaml
freeze_spatial: true
clips: {frames: 9, stride: 4}
train: {steps: 300, batch_size: 2, lr: 1.0e-3, ckpt_every: 200}
