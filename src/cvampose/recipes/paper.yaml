# The published method exactly (Zhao, Quan, Matuszewski, BMVC 2024, and its code JZhao12/CVAM-Pose).
# The settings dataclasses' defaults are the published values, so this recipe overrides nothing:
# `cvampose recipes show paper` prints every value, and tests/test_recipes.py checks each against its source.
name: paper
version: 1
description: >
  The published method: 128 px crops clipped at the image border, bicubic resize, the published clean
  target (the model at its GT pose seen from the origin, tight square), the paper preset, lr 1e-4, batch
  128, bootstrapped training loss (largest quarter of pixel errors) and the reconstruction sum for
  validation, no input augmentation, ReduceLROnPlateau x0.2 patience 50 to 1e-6 and early stop 50; the
  published heads (128,64,32,16 and 128,64,32,16,8,4) trained full batch with lr 3e-3, patience 500, early
  stop 1000, plain L1 on R_m2c from mu, raw pixel/mm coding.
preprocess: {}
train_cvae: {}
train_heads: {}
