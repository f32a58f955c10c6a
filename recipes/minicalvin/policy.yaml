# Tiny CPU recipe: a small goal-guided diffusion policy on expert chains of the embedded benchmark at
# 64 px (`gevrm collect --mode chains`; 4000 steps: about 10 min on one torch thread).
#   gevrm train policy --recipe recipes/minicalvin/policy.yaml --data mini.h5 --out runs/mini/policy
# Ablations: --set model.goal_fusion=late --set model.sa_lambda=1 (the paper's two encoders with state
# alignment), --set model.kind=mlp (Table 7 "MLP"). The paper's design is recipes/calvin_abc_d/policy.yaml.
# Measured choices: README "What the policies need" (one training run per row, 50 chains, oracle goals).
#
# Deviations from the paper/jaxrl_m, each needed for a ~2000-step CPU run:
# - goal_fusion early, sa_lambda 0: observation and goal stacked into one 6-channel encoder (bridge_data_v2's
#   CALVIN policies) instead of two encoders aligned by SA. First subtask with oracle goals: two encoders
#   with SA 5/50, without SA 8/50, early fusion 11/50, early fusion without robot_delta 17/50.
# - encoder: 2 stages x 2 blocks, width 32, spatial-softmax keypoints (ResNet-34 at 64 px is out of reach
#   on 2 cores; averaged features of a width-16 encoder had cosine 0.9998 between frames).
# - score.noise_samples: 8 noise draws per image encoding (jaxrl_m: 1), score.clip_target: x0, dropout 0.
# - lr 1e-3 with 100 warm-up steps and EMA 0.99 (paper: 3e-4, 2000 warm-up, EMA 0.998 -- longer than
#   the whole run).
# - model.lowdim [robot_obs]: proprioception, angles as sin/cos (paper: the image only). Not robot_delta, the
#   arm's last move: it predicts the next action so well that the policy copies motion instead of reading
#   the goal (two encoders: 5/50 with it, 11/50 without).
# - dataset.goal last + lang_only: the goal is the language window's last frame (the frame before the
#   step that solves the subtask), which is what the closed loop shows with goal_select=final: the oracle
#   stops on that same frame, the planner's last generated frame lies 48 steps ahead. With goals 1 step
#   ahead (Algorithm 1 literally, 64 px) the goal differs from the current frame by 1.1/255: no signal.
model:
  kind: diffusion
  encoder: {depths: [2, 2], base_width: 32, groups: 4, act: swish, add_spatial_coordinates: true, input_norm: bridge, pooling: spatial_softmax}
  goal_fusion: early
  shared_encoder: false
  alignment: {num_prototypes: 64, temperature: 0.1, sinkhorn_eps: 0.05, sinkhorn_iters: 3, freeze_prototypes_steps: 50, queue_length: 0}
  sa_lambda: 0.0
  score: {diffusion_steps: 20, beta_schedule: cosine, time_dim: 32, num_blocks: 2, hidden_dim: 128, dropout: 0.0, use_layer_norm: true, clip_sample: 1.0, clip_target: x0, noise_samples: 8}
  action_dim: 7
  horizon: 4
  image_size: 64
  action_norm: none
  gripper_index: 6
  gripper_binarize: true
  lowdim: [robot_obs]
dataset:
  camera: rgb_static
  action_key: rel_actions
  goal: {mode: last}
  lang_only: true
  augment: {enabled: true}
  # with --set dataset.goal_recon.vae=VAE, half the goals are that VAE's decoding, as planner goals look in
  # the closed loop (off by default: it halved oracle-goal success in a demo-length run, bench/README.md §2.13)
  goal_recon: {prob: 0.5, frames: 17, interval: 4}
train:
  steps: 4000  # 2000 steps: 17/50 first subtasks with oracle goals, 4000: 28/50 (README "What the policies need")
  batch_size: 32
  lr: 1.0e-3
  warmup_steps: 100
  schedule: cosine
  grad_clip: null
  ema_decay: 0.99
  log_every: 100
  ckpt_every: 500
