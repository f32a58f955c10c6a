# The paper's closed loop (GEVRM appendix "GEVRM test hyperparameters"; Algorithm 1) on CALVIN's scene D:
#   gevrm eval --recipe recipes/calvin_abc_d/eval.yaml --env calvin --calvin-root task_ABC_D/validation
# (paths are relative to the working directory: run from the repository root or point them at your runs;
# `--set policy.replan_every=10` overrides one setting). Counts in PIXEL frames: plans of 51 frames
# (15 latents) from 5 condition frames (2 latents) give 46 future frames, >= replan_every 20 + goal_offset 0,
# so no step of a plan tracks a clamped goal (policies/gevrm/algorithm1.py checks this).
# Open-Sora's condition_frame_length counts LATENT frames; reading the paper's 5 as pixel frames is our choice.
# Under torchrun each rank runs on cuda:LOCAL_RANK (and renders on that GPU with --renderer egl).
scene: D
chains: 1000
policy:
  name: gevrm
  checkpoint: runs/calvin/policy/checkpoints/last
  goals: planner
  planner: runs/calvin/planner/checkpoints/last
  replan_every: 20
  condition_frames: 5
  goal_frames: 51
  goal_offset: 0
  planner_steps: 50
  cfg_scale: 7.0
  temperature: 1.0
  action_chunk: 1
  precision: auto      # bf16 autocast on CUDA (the paper's Table 6), fp32 on CPU; TF32 on CUDA
  # The planner's text: instructions come from text_cache.safetensors in the planner's run folder (written
  # by `gevrm train planner` with CALVIN's 34 validation instructions), so T5 is not loaded; an instruction
  # it lacks loads T5 once from t5_path (this machine's folder; null: the path the checkpoint recorded).
  t5_path: null
  text_cache: null     # null: <planner run>/text_cache.safetensors
  text_device: auto    # cuda:LOCAL_RANK when CUDA is available, else cpu
  text_dtype: auto     # bf16 on CUDA, fp32 on CPU
