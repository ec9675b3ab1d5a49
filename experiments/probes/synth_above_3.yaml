# A probe, not a named scale: the cpu scale with the FT-RS synthetic data aimed above 3 m/s (docs/results.md).
name: cpu-synth-above-3
description: the cpu scale with FT-RS synthetic speeds from 3 to 8 m/s (a probe)
corpus: {vehicles: 2000, seconds: 20.0, seed: 0}
pretrain: {optcar_epochs: 5, anycar_epochs: 6, ikd_epochs: 4, windows_per_epoch: 32768, batch_size: 512}
collect: {minutes: 5.0, specialist_minutes: 30.0, seed: 1}
finetune: {epochs: 4, windows_per_epoch: 16384, batch_size: 512, synth_windows: 100000, synth_min_speed: 3.0}
table1: {terrains: [road, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0, 6.0], repeats: 1, seconds: 15.0, samples: 128}
context: {terrains: [road, gravel, grass, mulch, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0], seconds: 10.0, samples: 64, stride: 10}
