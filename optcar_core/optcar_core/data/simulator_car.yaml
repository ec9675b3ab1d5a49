# The nominal car of the pretraining simulators (RandomisationConfig.base_vehicle: simulator).
# Fields of optcar_core.dynamics.plant.PlantParams; missing fields keep the target car's values.
#
# The randomised pretraining vehicles are drawn around this car. Mass, inertia, geometry, limits and
# the actuator lags are the target car's spec-sheet values (and are randomised widely anyway). What
# differs is the physics a simulator fixes and a real car does not ask about: the tire curve's
# shape and fall-off beyond the peak, the tire transients (relaxation lengths, carcass damping) and
# the drivetrain's reflected inertia. The target car (PlantParams() on the terrain plant) keeps its
# own values, so a model pretrained here meets a sim-to-real gap on the car, as in the paper.
# docs/experiments.md lists these differences beside the others (odometry noise, the DBM half).
tire_c_lat: 1.3                 # target 1.4: a broader lateral peak
tire_e_lat: 0.3                 # target 0.0: a gentler fall-off beyond the peak
tire_c_long: 1.65               # target 1.6
tire_e_long: 0.3                # target 0.0
relaxation_length_long: 0.05    # target 0.1 m: quicker longitudinal tire transients
relaxation_length_lat: 0.08     # target 0.15 m: quicker lateral tire transients
tire_damping: 0.002             # target 0.005 s
drivetrain_inertia: 0.6         # target 1.0 kg: a lighter reflected drivetrain
rolling_speed: 0.1              # target 0.05 m/s
