# A probe, not a named scale: the cpu scale with a quarter of the FT-RS synthetic windows (docs/results.md).
name: cpu-synth-25k
description: the cpu scale with 25 K FT-RS synthetic windows instead of 100 K (a probe)
corpus: {vehicles: 2000, seconds: 20.0, seed: 0}
pretrain: {optcar_epochs: 5, anycar_epochs: 6, ikd_epochs: 4, windows_per_epoch: 32768, batch_size: 512}
collect: {minutes: 5.0, specialist_minutes: 30.0, seed: 1}
finetune: {epochs: 4, windows_per_epoch: 16384, batch_size: 512, synth_windows: 25000}
table1: {terrains: [road, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0, 6.0], repeats: 1, seconds: 15.0, samples: 128}
context: {terrains: [road, gravel, grass, mulch, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0], seconds: 10.0, samples: 64, stride: 10}
