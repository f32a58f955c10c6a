# The paper's behavior-planner recipe (GEVRM appendix, "Behavior planner training" table; Open-Sora v1.2
# stage-3 settings, opensora.md §7): STDiT3-XL/2 on OpenSoraVAE_V1_2 latents, frozen T5-XXL text,
# 51 frames at 256x256, bf16, AdamW lr 1e-4 eps 1e-15, warm-up 1000, grad clip 1.0, EMA 0.99, batch 6.
#   torchrun --nproc_per_node 8 -m gevrm_cli train planner --recipe recipes/calvin_abc_d/planner.yaml \
#       --data calvin_abc.h5 --vae runs/calvin/vae --set planner.text.t5_path=/weights/t5-v1_1-xxl \
#       --set train.sharding=fsdp --out runs/calvin/planner
# (the paper trains the real-robot DiT for 12,000 iterations; set train.steps for your budget)
# train.batch_size is PER PROCESS (Open-Sora's bs is per GPU): 8 GPUs x 6 = 48 clips per step; set
# train.global_batch_size instead to fix the total. Activation checkpointing is on (stdit.grad_checkpoint,
# as Open-Sora trains XL/2): without it ~23k tokens x 56 blocks of activations do not fit an 80 GB GPU.
# T5: rank 0 encodes every training instruction and CALVIN's 34 validation ones ONCE (on its GPU, bf16)
# into runs/calvin/planner/text_cache.safetensors before step 1; the other ranks, --resume and
# `gevrm eval` read that file and never load T5 (planner.text.device / dtype say where it would run).
# Condition frames: Open-Sora's condition_frame_length counts LATENT frames; we read the paper's "5"
# as 5 pixel frames = 2 latents (masks.condition_latents below; eval.yaml policy.condition_frames: 5).
# Start from the released Open-Sora v1.2 weights (as GEVRM does), loaded strictly; the run's config.json
# ("pretrained") and log say what was loaded, with each file's sha256:
#   --set model.stdit_init=/weights/OpenSora-STDiT-v3 --set model.vae_init=/weights/OpenSora-VAE-v1.2  (instead of --vae)
model:
  stdit_init: null
  vae_init: null
  stdit_allow_fresh: []  # e.g. [y_embedder.] for a text encoder of another width than T5-XXL's 4096
planner:
  vae:  # replaced by the --vae checkpoint's architecture (a partial block overrides the tiny CPU default)
    spatial: {block_out_channels: [128, 256, 512, 512], layers_per_block: 2, norm_num_groups: 32}
    temporal: {filters: 128, num_res_blocks: 4, num_groups: 32, causal_norm: false}
    shift: [-0.1, 0.34, 0.27, 0.98]
    scale: [3.85, 2.32, 2.33, 3.06]
  stdit: {hidden_size: 1152, depth: 28, num_heads: 16, patch_size: [1, 2, 2], qk_norm: true, freeze_y_embedder: true,
          caption_channels: 4096, model_max_length: 300, grad_checkpoint: true}
  text:
    kind: t5
    t5_path: null  # a local DeepFloyd/t5-v1_1-xxl folder (required unless the run's text cache holds every instruction)
    t5_dim: 4096   # checked against the folder's config.json d_model
    device: auto   # cuda:LOCAL_RANK when CUDA is available, else cpu
    dtype: auto    # bf16 on CUDA, fp32 on CPU
    hash: {dim: 4096, max_length: 300}
  flow: {sample_method: logit-normal, use_timestep_transform: true, num_sampling_steps: 50, cfg_scale: 7.0}
  masks:  # GEVRM appendix "Random Mask settings"
    random: 0.025
    intepolate: 0.025
    quarter_random: 0.025
    quarter_head: 0.75
    quarter_tail: 0.025
    quarter_head_tail: 0.05
    image_random: 0.0
    image_head: 0.025
    image_tail: 0.025
    image_head_tail: 0.05
    # Not in the paper's table: at 51 frames (15 latents) quarter_head alone gives the test-time pattern
    # (first 2 latents = 5 condition pixel frames) in 25 % of masks, above the checked 10 %.
    condition_prefix: 0.0
    condition_latents: [2]  # latent frames
  fps: 30.0
clips:
  camera: rgb_static
  frames: 51
  frame_interval: 1
  size: 256
  source: lang
  stride: 4
train:
  steps: 12000
  batch_size: 6
  lr: 1.0e-4
  eps: 1.0e-15
  weight_decay: 0.0
  warmup_steps: 1000
  schedule: constant
  grad_clip: 1.0
  ema_decay: 0.99
  precision: bf16
  num_workers: 8
  log_every: 10
  ckpt_every: 200
  keep_last: 3
  seed: 42
  device: auto
