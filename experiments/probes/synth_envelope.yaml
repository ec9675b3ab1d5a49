# A probe, not a named scale: the cpu scale with the FT-RS synthetic turns kept within the lateral
# acceleration of each terrain's real driving (docs/results.md, "Probes"): the DBM's tires have no
# friction limit, so the paper's synthetic steering turns it at over 1 g at 6 m/s. Does data that is
# fast but not past the grip the real driving showed give FT-RS its 6 m/s tracking back without the
# 4 m/s loss that capping the speeds cost?
name: cpu-synth-envelope
description: the cpu scale with FT-RS synthetic turns within the real driving's lateral acceleration (a probe)
corpus: {vehicles: 2000, seconds: 20.0, seed: 0}
pretrain: {optcar_epochs: 5, anycar_epochs: 6, ikd_epochs: 4, windows_per_epoch: 32768, batch_size: 512}
collect: {minutes: 5.0, specialist_minutes: 30.0, seed: 1}
finetune: {epochs: 4, windows_per_epoch: 16384, batch_size: 512, synth_windows: 25000, synth_envelope_factor: 1.0}
table1: {terrains: [road, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [4.0, 6.0], repeats: 3, seconds: 15.0, samples: 128}
context: {terrains: [road, gravel, grass, mulch, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0], seconds: 10.0, samples: 64, stride: 10}
