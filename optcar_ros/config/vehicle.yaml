# The stack on the car: odom_ingest, history_buffer, mppi_controller, pwm_output, teleop.
# Used by optcar_ros/launch/vehicle_launch.py and launch_scripts/vehicle.sh (--ros-args --params-file).
# Every key is a declared parameter; an unknown key or a value out of range stops the node at start-up.
/**:
  ros__parameters:
    frame_id: odom              # the localiser's odom frame: ingest expects it, the reference, ~/plan and
    child_frame_id: base_link   # ~/rollouts, ~/car are in it; the car's body frame. No tf2 here: data in another frame is refused
    actuation:                  # calibrate with docs/deployment.md; both maps are hard-clamped to [min_us, max_us]
      esc:
        pulses: {neutral_us: 1500.0, min_us: 1000.0, max_us: 2000.0}
        v_full: 8.0             # m/s at full forward effort (feedforward scale)
        v_reverse: 2.0          # m/s at full reverse effort
        slew_us_per_s: 4000.0
        reversed: false         # true: forward effort gives pulses below neutral (an ESC wired the other way)
      servo:
        pulses: {neutral_us: 1500.0, min_us: 1100.0, max_us: 1900.0}
        steer_max: 0.41         # rad at max_us
        slew_us_per_s: 6000.0
        reversed: false         # true: a left (positive) angle gives pulses below neutral; calibration suggests it
      gains: {kp: 0.0, kd: 0.0}   # feedforward only, as the DBM assumes; a small kp absorbs ESC calibration error

odom_ingest:
  ros__parameters:
    odom_topic: /odom           # SuperOdometry's output
    max_age: 0.2
    max_future: 0.05            # s: a stamp further ahead of the node clock is refused
    jump_distance: 0.5
    max_gap: 0.1
    confirm: 3                  # samples that must agree on a jump, gap or clock jump before the history resets

history_buffer:
  ros__parameters:
    steps: 250
    command_topic: /optcar/cmd_applied   # what pwm_output acted on: teleop's commands, neutral while disengaged

mppi_controller:
  ros__parameters:
    trigger: timer              # 50 Hz on the node clock
    max_history_age: 0.1
    model: default              # the shipped OptCar FT-RS when there is one, else dbm; or dbm, a shipped name, a .pt path
    sysid: target               # DBM parameters when model is dbm (or ikd): a preset, or optcar sysid's params.yaml
    device: auto
    delay_steps: 4              # transport delay + servo lag, in control steps; -1 takes the delay optcar sysid identified in the sysid file
    mppi:
      samples: 600
      horizon: 50
      plan_rollout: false       # ~/plan shows the nominal sample: one rollout a step fewer
      selection: weighted       # the new plan: the cost-weighted mean of the samples, or best (the lowest-cost one)
    # compile, bf16 and mppi.cuda_graph turn on the GPU's fast paths (docs/deployment.md, "The GPU's fast paths")
    cost: {v_ref: 4.0}          # live: cost.v_ref, the weights and mppi.lambda_ take `ros2 param set` while driving
    # figure8 centred at origin [m] and turned by yaw [rad] in the odom frame (the localiser's origin is
    # rarely the field's centre); or kind: file with file: PATH (.csv x,y[,speed] or .yaml); or kind: topic
    reference: {kind: figure8, amplitude: 8.3, origin: [0.0, 0.0], yaw: 0.0}
    output_timeout: 0.5         # s without pwm_output's heartbeat (/optcar/output): ERROR, neutral commands
    car: {length: 0.9, width: 0.5, height: 0.3}   # m: the ~/car box in RViz and Foxglove, centred at base_link

pwm_output:
  ros__parameters:
    backend: sysfs              # topic | sysfs | pca9685
    watchdog_timeout: 0.1       # also the failsafe's: this process silent that long, and it writes neutral
    failsafe: true              # a second process that writes neutral when this one dies (docs/deployment.md)
    sysfs: {root: /sys/class/pwm, chip: 0, esc_channel: 0, servo_channel: 1}
    engage:                     # starts disengaged (neutral), also after a restart, until ~/engage (std_srvs/SetBool)
      deadman: joy              # joy: a held button on joy_topic | heartbeat: std_msgs/Bool true on heartbeat_topic
      joy_topic: /joy
      deadman_button: 4         # LB on a common gamepad; teleop's own deadman is another button (teleop.yaml)
      heartbeat_topic: /optcar/heartbeat
      deadman_timeout: 0.2      # s without a deadman message: disengaged (run joy_node at autorepeat_rate >= 20 Hz)
      controller_status: "mppi_controller: control loop"   # its ERROR on /diagnostics disengages
      auto: false               # never true on the car (refused on a hardware backend)
    mux:
      teleop_timeout: 0.1       # s: teleop (/optcar/teleop/cmd) wins over /optcar/cmd while this recent
    mode: drive                 # drive (follow /optcar/cmd) | calibrate (sweep the ESC and servo and fit the maps)
    calibration:                # mode calibrate only, with odom_ingest running (docs/deployment.md). The ESC sweep
      # drives ~50 m straight (hold_s at each level, neutral settle_s between), the servo sweep circles of
      # ~1.3 m radius at servo_effort; stop the car by killing the node (it writes neutral on the way out).
      output: calibration       # directory: calibration.yaml (the fitted actuation: block, a second --params-file),
      #                           calibration.png and samples.csv
      esc_levels: [0.1, 0.2, 0.3, 0.4, 0.5]   # forward efforts, servo at neutral
      reverse: false            # also sweep reverse_levels (a brake-then-reverse ESC brakes on the first)
      reverse_levels: [-0.2, -0.3]
      servo_levels: [-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0]   # unit levels of the servo range
      servo_effort: 0.15        # ESC effort during the servo holds
      hold_s: 4.0               # s per level; the last steady_fraction of it is the steady state
      settle_s: 2.0             # s at neutral before each level and at the end
      steady_fraction: 0.5
      max_effort: 0.6           # safety cap: a level beyond it stops the node at start-up
      wheelbase: 0.54           # m, l_f + l_r of the DBM vehicle (vehicles/target.yaml)
      min_samples: 10           # steady samples a level needs to count
      min_speed: 0.2            # m/s; slower counts as "did not move" (deadband)
      steady_tolerance: 0.05    # drift over the steady window before a "not settled" warning
      asymmetry_tolerance: 0.03 # left/right steer_max difference before a warning

teleop:                         # /joy -> /optcar/teleop/cmd while deadman_button is held (pwm_output's mux: teleop wins)
  ros__parameters:
    joy_topic: /joy
    deadman_button: 5           # RB on a common gamepad; the same index as pwm_output's engage.deadman_button
    #                             makes one button the deadman of both
    speed_axis: 1               # left stick up: forward
    steer_axis: 3               # right stick left: left
    invert_speed: false
    invert_steer: false
    speed_max: 2.0              # m/s at full stick: hand driving for data, not racing
    reverse_max: 1.0
    steer_max: 0.41             # rad
    speed_slew: 2.0             # m/s per s
    steer_slew: 2.0             # rad per s
    deadzone: 0.05
    rate_hz: 50.0
    joy_timeout: 0.25           # s without /joy: stop publishing
