# `cvampose demo --quick` and the end-to-end tests: the cpu recipe at toy size (seconds, not results).
name: quick
version: 4
base: cpu
description: >
  The cpu recipe on the tiny synthetic dataset in seconds: 16 px crops, the smoke preset for 2 epochs,
  the published head widths for 50 epochs. For checking that the pipeline runs, not for accuracy.
preprocess:
  size: 16                 # the smoke preset's input
train_cvae:
  preset: smoke
  epochs: 2
train_heads:
  epochs: 50
  translation_epochs: 50
  min_steps: 0                         # a tiny set makes a step per epoch: 50 epochs, not 450
  rotation_hidden: 128,64,32,16        # the published widths: a tenth of the cpu recipe's work per step
  translation_hidden: 128,64,32,16,8,4
refine:
  candidate_modes: 2                   # the refinement runs, on a few candidates and renders (seconds)
  candidate_neighbours: 2
  max_renders: 24
