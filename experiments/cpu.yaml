# A reduced scale for a 2-core CPU, run in the background when no GPU comes (a few hours). Models of
# this scale are labelled "scale: cpu" in their model cards and wherever they are used.
name: cpu
description: a few hours of a 2-core CPU (labelled scale cpu)
corpus: {vehicles: 2000, seconds: 20.0, seed: 0}
pretrain: {optcar_epochs: 5, anycar_epochs: 6, ikd_epochs: 4, windows_per_epoch: 32768, batch_size: 512}
collect: {minutes: 5.0, specialist_minutes: 30.0, seed: 1}
# FT-RS: 25 K synthetic windows beside the ~46 K real ones; 100 K (the first cpu run) pulled the model
# towards the identified DBMs' errors (docs/results.md, "Probes").
finetune: {epochs: 4, windows_per_epoch: 16384, batch_size: 512, synth_windows: 25000}
table1: {terrains: [road, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0, 6.0], repeats: 3, seconds: 15.0, samples: 128}
context: {terrains: [road, gravel, grass, mulch, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0], seconds: 10.0, samples: 64, stride: 10}
