# What fits in about 40 minutes of one H100, in calls of under 10 minutes (scripts/gpu_experiments.sh):
# 20 K vehicles of 20 s (about 14 M windows), epochs of 2 M random windows.
name: gpu
description: about 40 minutes of one H100
corpus: {vehicles: 20000, seconds: 20.0, seed: 0}
pretrain: {optcar_epochs: 20, anycar_epochs: 15, ikd_epochs: 8, windows_per_epoch: 2000000, batch_size: 4096, compile: true}
collect: {minutes: 5.0, specialist_minutes: 30.0, seed: 1}
# FT-RS: 25 K synthetic windows beside the ~46 K real ones, the ratio the cpu probe found better than
# 100 K (docs/results.md, "Probes"); this run is the first to check it at more epochs.
finetune: {epochs: 30, windows_per_epoch: 262144, batch_size: 4096, synth_windows: 25000}
table1: {terrains: [road, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0, 6.0], repeats: 3, seconds: 15.0, samples: 600}
context: {terrains: [road, gravel, grass, mulch, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0, 6.0], seconds: 15.0, samples: 600, stride: 5}
