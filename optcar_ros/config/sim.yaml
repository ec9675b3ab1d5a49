# The stack against the mock vehicle in lockstep simulated time (launch_scripts/sim_closed_loop.sh,
# optcar_ros/launch/sim_launch.py, make demo). Same nodes and the same process layout as on the car
# (optcar_compose runs pwm_output, with its failsafe, as a process of its own); the differences are marked.
/**:
  ros__parameters:
    use_sim_time: true          # sim: the mock vehicle publishes /clock
    actuation:
      esc:
        pulses: {neutral_us: 1500.0, min_us: 1000.0, max_us: 2000.0}
        v_full: 8.0
        v_reverse: 2.0
        slew_us_per_s: 4000.0
      servo:
        pulses: {neutral_us: 1500.0, min_us: 1100.0, max_us: 1900.0}
        steer_max: 0.41
        slew_us_per_s: 6000.0
      gains: {kp: 0.0, kd: 0.0}   # feedforward only, as the DBM assumes; a small kp absorbs ESC calibration error

odom_ingest:
  ros__parameters:
    max_age: 0.0                # sim: the clock may run ahead of a sample between steps

history_buffer:
  ros__parameters:
    steps: 250
    command_topic: /optcar/cmd_applied   # what pwm_output acted on: teleop's commands, neutral while disengaged

mppi_controller:
  ros__parameters:
    trigger: history            # sim: one step per history message (lockstep)
    model: dbm
    sysid: "plant:road"         # the plant's linearised DBM on the terrain (an oracle); optcar sysid's params.yaml
    #                             gives the DBM a real team would have
    device: cpu
    delay_steps: 4              # the plant's 2-step transport delay + its 50 ms servo lag (about 2 steps)
    mppi: {samples: 600, horizon: 50, selection: weighted}   # selection: weighted or best (the lowest-cost sample)
    cost: {v_ref: 4.0}
    reference: {kind: figure8, amplitude: 8.3}
    output_timeout: 1.0         # sim: pwm_output's heartbeat may wait behind a slow step on a busy CPU

pwm_output:
  ros__parameters:
    backend: topic              # sim: /optcar/pwm to the mock vehicle
    watchdog_timeout: 1.0       # sim: a margin for slow CPUs (steady clock; lockstep time stands still meanwhile);
    #                             also the failsafe's heartbeat timeout
    engage:                     # sim: engaged with no operator (the car starts disengaged and needs ~/engage
      auto: true                #   and a held deadman); refused on a hardware backend
      deadman: none

mock_vehicle:
  ros__parameters:
    lockstep: true
    plant: plant
    terrain: road
    odom_rate_hz: 50.0
    seconds: 15.0
    start_delay: 2.0
