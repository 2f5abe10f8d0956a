# Simulated plant (tensegrity_sim/plant.py), ROS 2 parameter-file format: the plant_sim node
# reads it with --params-file, lockstep tools with load_params('plant_sim'), which merges the
# '/**' section of mechanism.yaml (mechanism, limits, sample_time) underneath.
# Values and their reasons: doc/plant.md.
/**/plant_sim:
  ros__parameters:
    profile: realistic         # ideal | realistic (PlantConfig.from_params(..., profile=) wins)
    integration_step: 0.001    # RK4 step (s): 7 substeps per 7 ms sample
    delay_samples: 0           # transport delay of the measurements (samples)
    external_torque_max: 0.1   # N m, |external_torque| clamp (stiffness_probe: 0.02 N m)
    external_torque_timeout: 0.5   # s: a torque not re-sent this long is released, so a
                                   # publisher that dies mid-push does not leave it on (the
                                   # experiment re-sends it every sample; by hand: ros2 topic
                                   # pub -r 10 or faster); 0 = kept until the next message
    drive:                     # velocity loop of each drive, pulley-shaft units
      bandwidth: 400.0         # kp / I_m (rad/s): kp = 0.144 N m s/rad with I_m = 3.6e-4
      integral_corner: 100.0   # ki / kp (rad/s): ki = 14.4 N m/rad, double pole at -200 rad/s
      torque_limit: 0.4        # N m at the pulley (~ RE25-class motor through a 19:1 gearhead)
      velocity_limit: 50.0     # rad/s at the pulley (~ 9000 motor rpm / 19)
    sensors:                   # resolutions: hardware properties, the same in every profile
      encoder_counts_per_rev: 1600   # end-effector encoder, 0.225 deg (paper)
      motor_counts_per_rev: 2048     # 512-line motor encoder, quadrature
      gear_ratio: 19.0               # motor rev per pulley rev; rho resolution 1.6 um
      velocity_unit_rpm: 1.0         # drive velocity actual in motor rpm; 5.5e-5 m/s of cable
    profiles:
      ideal:                   # true = nominal parameters, no friction, perfect load cells
        param_error: {k: 0.0, m: 0.0, I_m: 0.0, C_v: 0.0}
        coulomb_torque: 0.0
        coulomb_spread: 0.0
        friction_velocity: 0.05
        joint_damping: 0.0
        force_noise_std: 0.0
        force_offset_max: 0.0
        force_gain_error: 0.0
      realistic:               # seeded: magnitudes drawn in [1/2, 1] x value, random sign
        param_error: {k: 0.03, m: 0.05, I_m: 0.05, C_v: 0.20}   # relative
        coulomb_torque: 0.005      # N m at the pulley (5 % of the 0.1 N m holding torque)
        coulomb_spread: 0.2        # relative, between the two motors
        friction_velocity: 0.05    # rad/s, tanh smoothing (0.5 mm/s of cable)
        joint_damping: 2.0e-4      # N m s/rad at the pivots (damping ratio ~0.5 %)
        force_noise_std: 0.03      # N, load cell + ADC noise per sample
        force_offset_max: 0.1      # N, residual offset after tare
        force_gain_error: 0.01     # relative gain (calibration) error
