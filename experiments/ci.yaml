# A smoke run of the whole chain on a CPU in the test suite: every stage runs and writes its outputs;
# the models it makes are not meant to drive.
name: ci
description: CPU smoke run of every stage (not a result)
corpus: {vehicles: 16, seconds: 8.0, seed: 0}
pretrain: {optcar_epochs: 1, anycar_epochs: 1, ikd_epochs: 1, windows_per_epoch: 256, batch_size: 128}
collect: {minutes: 0.5, specialist_minutes: 0.5, seed: 1}
finetune: {epochs: 1, windows_per_epoch: 256, batch_size: 128, synth_windows: 512}
table1: {terrains: [road], speeds: [2.0], repeats: 1, seconds: 0.5, samples: 16}
context: {terrains: [road, mulch], speeds: [2.0], seconds: 5.4, samples: 16, stride: 4, controller: dbm}
