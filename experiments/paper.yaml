# The paper's scale (sections 4-5): 2 M pretraining trajectories, 500 pretraining epochs, 200
# fine-tuning epochs, 5 minutes of real driving per terrain and 400 K synthetic windows.
# Estimated cost: 2 M trajectories of 20 s hold about 1.4 G windows, so 500 epochs are 7e11 windows;
# at the measured 144 K windows/s of one H100 that is about 1,350 H100-hours per model, three models
# about 4,000 H100-hours (a multi-node torchrun job). Fine-tuning: 200 epochs of about 150 K
# windows (20 min real + 400 K synthetic, about 0.55 M windows) is about 0.2 H100-hours per recipe.
name: paper
description: the paper's scale (about 4,000 H100-hours of pretraining; see the header)
corpus: {vehicles: 2000000, seconds: 20.0, seed: 0}
pretrain: {optcar_epochs: 500, anycar_epochs: 500, ikd_epochs: 500, windows_per_epoch: 0, batch_size: 4096, compile: true}
collect: {minutes: 5.0, specialist_minutes: 30.0, seed: 1}
finetune: {epochs: 200, windows_per_epoch: 0, batch_size: 4096, synth_windows: 400000}
table1: {terrains: [road, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0, 6.0], repeats: 3, seconds: 15.0, samples: 600}
context: {terrains: [road, gravel, grass, mulch, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0, 6.0], seconds: 15.0, samples: 600, stride: 5}
