# A probe, not a named scale: synth_envelope.yaml with the FT-RS synthetic turns allowed to 1.5 times
# the lateral acceleration of each terrain's real driving (docs/results.md, "Probes"). The driver of
# the collected data keeps well inside the grip (its 99th percentile on road is about half of a g), so
# the envelope of the data is a cautious bound; how much does the answer depend on the factor?
name: cpu-synth-envelope-1.5
description: the cpu scale with FT-RS synthetic turns within 1.5x the real driving's lateral acceleration (a probe)
corpus: {vehicles: 2000, seconds: 20.0, seed: 0}
pretrain: {optcar_epochs: 5, anycar_epochs: 6, ikd_epochs: 4, windows_per_epoch: 32768, batch_size: 512}
collect: {minutes: 5.0, specialist_minutes: 30.0, seed: 1}
finetune: {epochs: 4, windows_per_epoch: 16384, batch_size: 512, synth_windows: 25000, synth_envelope_factor: 1.5}
table1: {terrains: [road, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [4.0, 6.0], repeats: 3, seconds: 15.0, samples: 128}
context: {terrains: [road, gravel, grass, mulch, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0], seconds: 10.0, samples: 64, stride: 10}
