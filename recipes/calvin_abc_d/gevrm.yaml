# The paper's closed loop (GEVRM appendix "GEVRM test hyperparameters"; Algorithm 1) for
#   gevrm eval --policy gevrm --checkpoint recipes/calvin_abc_d/gevrm.yaml --scene D --chains 1000
# (relative paths are read next to this file; point them at your runs). Counts in PIXEL frames: plans of
# 51 frames (15 latents) from 5 condition frames (2 latents) give 46 future frames, >= replan_every 20
# + goal_offset 0, so no step of a plan tracks a clamped goal (policies/gevrm/algorithm1.py checks this).
checkpoint: ../../runs/calvin/policy/checkpoints/last
planner: ../../runs/calvin/planner/checkpoints/last
goals: planner
replan_every: 20
condition_frames: 5
goal_frames: 51
goal_offset: 0
planner_steps: 50
cfg_scale: 7.0
temperature: 1.0
action_chunk: 1
