# Tiny CPU planner, trained on pre-encoded latents of the two-stage VAE (vae_frames.yaml, then
# vae_clips.yaml): the study's best GEVRM planner (README "What caps GEVRM's goals": GEVRM 13/50 first
# subtasks against 6/50 for planner.yaml on the same latents). Encode once, then train:
#   gevrm encode runs/mini/vae --data mini.h5 --out runs/mini/latents.h5 --set clips.frames=17 \
#       --set clips.size=64 --set clips.stride=2 --set clips.frame_interval=4 --set clips.hold_past_window=true
#   gevrm train planner --recipe recipes/minicalvin/planner_latents.yaml --data runs/mini/latents.h5 --out runs/mini/planner
# Deviations from planner.yaml (and from GEVRM/Open-Sora), each measured:
# - flow.loc 1.0: logit-normal timesteps centred on the noisy half (Open-Sora: 0). At 0 the steps near pure
#   noise, where the sampler decides where things move, are trained least: a planner trained on 8 clips
#   alone estimated their x0 at noise level 0.98 no better than "nothing moves" (latent MSE 0.88 vs 0.83).
# - masks: every clip conditions on exactly the test-time prefix (2 latent frames = Algorithm 1's 5 pixel
#   frames) instead of GEVRM's mix: a planner this small has no capacity to spare for other mask types.
#   With loc 1 the 8-clip overfit regenerates its clips at the VAE's ceiling (SSIM 0.814 vs 0.822).
# - batch 32 for 3000 steps: on latents a step costs a twentieth of one on frames (about 7 min on one core).
inherit: planner.yaml
planner:
  flow: {num_sampling_steps: 20, cfg_scale: 2.0, loc: 1.0}
  masks: {random: 0.0, intepolate: 0.0, quarter_random: 0.0, quarter_head: 0.0, quarter_tail: 0.0,
          quarter_head_tail: 0.0, image_random: 0.0, image_head: 0.0, image_tail: 0.0, image_head_tail: 0.0,
          condition_prefix: 1.0, condition_latents: [2]}
clips: {hold_past_window: true}
train:
  steps: 3000
  batch_size: 32
  ckpt_every: 1000
