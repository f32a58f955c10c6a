# Tiny CPU recipe: a small STDiT3 planner that visibly learns the embedded mini-CALVIN clips in minutes.
# (gevrm demo's planner. For GEVRM's closed loop, planner_latents.yaml -- timesteps shifted towards noise,
# every mask the test-time prefix -- guides the policy better: 13/50 first subtasks against 6/50.)
# Encode the clips once (about 5x faster steps on CPU), then train on the latents:
#   gevrm encode --vae runs/mini/vae --data mini.h5 --out runs/mini/latents.h5 \
#       --set clips.frames=17 --set clips.size=64 --set clips.stride=2
#   gevrm train planner --recipe recipes/minicalvin/planner.yaml --data runs/mini/latents.h5 --out runs/mini/planner
# or straight from frames: --data mini.h5 --vae runs/mini/vae
# With --vae the VAE architecture and weights come from that checkpoint (the `vae:` block below is
# used only without it). Sections not listed take the full-size defaults, so keep them complete.
planner:
  vae:
    spatial: {block_out_channels: [8, 8, 16, 16], layers_per_block: 1, norm_num_groups: 4, micro_batch_size: null,
              scaling_factor: 1.0}
    temporal: {filters: 8, num_res_blocks: 1, num_groups: 4, causal_norm: true}  # exactly causal (trained from scratch)
    shift: [0.0, 0.0, 0.0, 0.0]
    scale: [1.0, 1.0, 1.0, 1.0]
  stdit: {hidden_size: 64, depth: 2, num_heads: 4, caption_channels: 32, model_max_length: 16, freeze_y_embedder: false}
  text:
    kind: hash
    hash: {dim: 32, max_length: 16}
  flow: {num_sampling_steps: 20, cfg_scale: 2.0}
  # GEVRM ratios, except that 0.25 of quarter_head goes to condition_prefix (exactly the first 2 latent
  # frames = Algorithm 1's 5 condition pixel frames): at 17-frame clips (5 latents) quarter_head only ever
  # conditions 1 latent, so the test-time pattern would appear in 0.1 % of masks instead of 25 %.
  masks: {random: 0.025, intepolate: 0.025, quarter_random: 0.025, quarter_head: 0.5, quarter_tail: 0.025,
          quarter_head_tail: 0.05, image_random: 0.0, image_head: 0.025, image_tail: 0.025, image_head_tail: 0.05,
          condition_prefix: 0.25, condition_latents: [2]}
clips:
  camera: rgb_static
  frames: 17
  # 4 control steps between frames: after the 5 condition frames, 12 generated ones reach 48 steps ahead
  # (the policy tracks the plan's last frame; with frame_interval 1 the plan ended 12 steps ahead).
  # The closed loop reads this interval from the checkpoint (GevrmPolicyConfig.plan_stride).
  frame_interval: 4
  size: 64
  source: lang
  stride: 2
train:
  steps: 1000
  batch_size: 4
  lr: 1.0e-3
  warmup_steps: 100
  grad_clip: 1.0
  ema_decay: 0.99
  eps: 1.0e-15
  log_every: 25
  ckpt_every: 500
