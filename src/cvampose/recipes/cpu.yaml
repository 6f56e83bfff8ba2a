# The command line's default recipe, and what `cvampose demo` uses: the compact preset on 2 CPU cores in
# about 20 minutes. Every value below was chosen on the validation split of the synthetic dataset
# (docs/design.md, docs/experiments/), never on test targets.
# Bump `version` when a value changes: run folders record the recipe's name and version.
name: cpu
version: 8
description: >
  The demo's settings for a CPU budget: 64 px padded crops with pixel-aligned (crop) targets, the compact
  preset for 3 epochs (bf16 where native), lr 1e-3, the plain reconstruction sum, gradient clipping at
  1000 and the ELBO as validation loss, and a pose-aware code (small heads on mu trained with the CVAE,
  weight 300, the rotation as a grid classification); 4x (rotation) and 2x (translation) wider heads on shuffled
  minibatches of 1024 for 20 (rotation) and 30 (centre, distance) epochs (more where that is under 450 steps),
  the lr along half a cosine to 1e-6 at each head's cap, the rotation as a
  classification over a 4,096-cell grid about the viewing ray (soft labels up to symmetry, validated on
  the rotation recall), trained on posterior draws (bf16 where native), normalized coding. At test time
  every pose is verified and refined against the image with the object's mesh (render and compare, RGB
  only, on the CPU): the heads' pose, 12 modes of the grid head and 12 nearest training poses scored,
  the best refined in rotation and translation.
preprocess:
  size: 64                 # the compact preset's input
  border: pad              # keeps the aspect of truncated objects (and is what crop targets align with)
  interpolation: auto      # bicubic, area for downscales over 2x
  target_view: crop        # val: same-object nearest-neighbour rotation error 62° vs 71° (centred targets)
train_cvae:
  preset: compact
  epochs: 3                # the demo's sizes scale the images, not the epochs (cvampose demo --help)
  lr: 0.001                # lr 1e-4 with the bootstrapped loss is tuned for ~1000 GPU epochs
  bootstrap: 1.0           # the plain sum reached a lower val loss within the budget
  val_criterion: elbo      # the demo's figures were measured with recon + 0.1 KL as the val loss
  bf16: null               # where native (AMX/AVX512_BF16, bf16 GPUs): several times faster; emulated: slower
  augment: false           # slowed learning within the budget (val loss 567 vs ~690 after 1,750 steps)
  grad_clip: 1000.0        # ~3x the typical late norm; one run without it blew up at epoch 19
  pose_weight: 300.0       # 1x val AR_MSSD/MSPD 0.150/0.365 vs 0.120/0.316 at W=0 (W=100: 0.143/0.355, W=1000: 0.110/0.289)
  pose_rotation: grid      # with the L1 6D regression as the pose loss, W=100 did not beat W=0 (rotation 66.0 vs 65.0 deg)
train_heads:
  epochs: 20               # the rotation head; its best val epoch was 16-18 of 30 at sizes 2x-8x (1x: min_steps makes it 29)
  translation_epochs: 30   # centre and distance still improve at 30 (2x, plateau: val AR_MSSD 0.246 at 60 vs 0.237)
  lr_schedule: cosine      # val AR_MSSD/MSPD vs plateau: 2x 0.252/0.524 vs 0.237/0.510, 4x 0.338/0.620 vs 0.321/0.602, 8x 0.381/0.668 vs 0.363/0.650; 1x 0.137/0.363 vs 0.148/0.367
  min_steps: 450           # unseen-mesh set (5 steps an epoch): val 0.070/0.269 vs 0.052/0.250 at 30 epochs; the demo takes 480
  batch_size: 1024
  rotation_hidden: 512,256,128,64
  translation_hidden: 256,128,64,32,16,8   # val AR_MSSD/MSPD 0.120/0.316 vs 0.119/0.315 at 4x the published widths, 1.5x cheaper
  coding: normalized
  rotation_loss: symmetric
  rotation_frame: allocentric
  latent_sampling: posterior
  rotation_head: grid      # val AR_MSSD 0.114 / AR_MSPD 0.301 (sigma 20) vs L1 regression 0.088 / 0.234, LUT 0.085 / 0.254
  rotation_decoder: auto   # unseen-mesh set: rerank val 0.078/0.293 vs head 0.070/0.269; the demo's 1x: head 0.119/0.315 vs 0.114/0.308
  bf16: null               # where native, as the CVAE; 1x val (bf16 emulated) 0.142/0.364 vs fp32 0.137/0.363
refine:
  refine: true             # demo 2x, 300 val crops (AR_MSSD/MSPD): heads 0.281/0.521, verified 0.384/0.625, refined 0.502/0.685
  candidate_modes: 12      # 16 modes + 16 neighbours: 0.499/0.686 at 95 ms a detection; 8 + 8: 0.493/0.681 at 81 ms
  candidate_neighbours: 12 # the LUT's rotations at the heads' translation: rotation coverage 0.767 at 16 vs the modes' 0.747
  coarse_scale: 0.5        # rendered rotations down to half the first step: 0.502/0.685 vs 0.494/0.685 at 0.25 (more renders)
  move_stride: 3           # warped moves on every 3rd hit: same val AR as every hit at a third of the cost
