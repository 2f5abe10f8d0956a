# MPC controller and inner tension loop (ROS 2 parameter-file format; load_params() merges the
# '/**' section of mechanism.yaml: mechanism.*, limits.*, sample_time).
# Units: SI. Weights multiply squared errors in SI units (m, rad, m/s, rad/s) and squared
# input increments (N m for the torque formulation, m/s for the velocity one).
# See doc/mpc.md for how the presets were chosen.
/**/mpc_controller:
  ros__parameters:
    formulation: torque        # torque (paper) | velocity (issue 6); not switchable mid-run
    horizon_p: 40              # prediction horizon Hp (steps of sample_time), paper: 40
    horizon_u: 40              # control horizon Hu <= Hp, paper: 40
    mode: tracking             # preset used at start
    # How the torque output u_k becomes the inner loop's tension set-point tau^d:
    #   predicted: the plan's predicted tension tension_lookahead steps ahead (eq. 11)
    #   static:    tau^d = C / R, the static balance of eq. (9) that the torque limits assume
    tension_conversion: static
    tension_lookahead: 1
    tension_constraints: false # torque formulation: also constrain predicted tensions
    tension_margin: 0.0        # N, tightening of predicted-tension constraints
    # Torque formulation: N the set-points may pass the tension limits (the load cells'
    # uncertainty: the limits hold for the true tensions, the set-points are servoed on
    # readings up to 0.1 N + 1 % off). 0.2 gives static error 0.000-0.02 deg on 20 seeds, but
    # under combined faults (a push, an infeasible reference) the rig was then trapped near
    # 137 deg; kept at 0 until that is understood (doc/mpc.md "Robust on every plant").
    # Keep equal to tension_loop.sensor_tolerance.
    sensor_tolerance: 0.0
    # N more while the end effector is outside the angle range the limits can hold (43.6-
    # 136.4 deg; torque: the limits +- sensor_tolerance):
    # out there every tension inside them pushes it further out, so only a wider band
    # brings it back (a start outside, a push, a long gap).
    recovery_margin: 0.3
    # Torque: N the input box keeps above tau_min where the current angle leaves room: the
    # room above tau_min at rest there (both tensions in the limits) less lower_margin_room,
    # capped at lower_margin; none below 48.5 deg or above 131.5 deg. A cable parked on 4 N
    # has nothing left for a measurement gap, in which the stopped motors let it sag
    # (doc/mpc.md; 0.3 held the gaps too, but put the 20-seed track_1s max at 0.97 deg).
    lower_margin: 0.2
    lower_margin_room: 0.5
    # Torque: samples of transport delay the measurements are known to have; the state is
    # predicted over them with the inputs sent meanwhile (0 = off; keep equal to
    # tension_loop.measurement_delay). Two samples: track_5s 14 deg -> 0.13 deg (doc/mpc.md).
    delay_compensation: 0
    # Torque: linearise and condense for the predicted next sample after the set-point is
    # out (real-time iteration), so that a sample costs only the free response, the gradient
    # and the QP: 0.55x the step after the sample (bench.mpc_step), the same RMSE over the
    # paper's experiments (doc/mpc.md, "Prepared ahead"). false: all of it after the sample.
    prepare_ahead: true
    reference:                 # cable references of angle-only trajectories (reference.py)
      pretension: 8.6          # nominal |tau| (N): K_theta = 0.985 N m/rad at 70 deg
      margin_fraction: 0.25    # keep this share of the tension band free on each side ...
      max_margin: 0.5          # ... but at most this much |tau| (N)
    solver:
      eps_abs: 1.0e-8          # on the scaled, normalised QP (see qp.py)
      eps_rel: 0.0
      max_iter: 200
      warm_start: true         # from the shifted previous solution
      update_preconditioner: false
      backend: daqp            # torque formulation: daqp | proxsuite (doc/mpc.md)
      velocity_backend: daqp   # velocity formulation: proxsuite | daqp (doc/mpc.md, step time)
    # Torque formulation presets: Q over [rho1, rho2, theta, rho1_dot, rho2_dot, theta_dot],
    # R over [dC1, dC2]. Start values: paper section 4.
    presets:
      tracking:
        q_diag: [1.0e-3, 1.0e-3, 8.0e+4, 1.0e-3, 1.0e-3, 50.0]
        r_diag: [9.0e+8, 9.0e+8]
      # Q_theta 5e5 (issue 15): track_1s torque 0.75-0.93 deg over 20 seeds in lockstep
      # (2.1e5: 0.90-1.18). With one sample of transport delay (--vary delay=1, what
      # hw_interface adds) track_5s is 0.25-0.27 deg on seeds 0 and 10 (2.1e5: 0.30-0.33);
      # 7e5 gives 0.54 and 1e6 oscillates (1.1 deg, also through hw_interface), so 5e5 is
      # the highest of the three that keeps that margin.
      tracking_fast:
        q_diag: [1.0e-3, 1.0e-3, 5.0e+5, 1.0e-3, 1.0e-3, 8.0]
        r_diag: [9.0e+8, 9.0e+8]
      stiffness:
        q_diag: [7.2e+5, 7.2e+5, 8.0e+4, 1.0, 1.0, 1.0e-3]
        r_diag: [7.0e+7, 7.0e+7]
      # Cables held where the reference puts them, the angle left free: the mechanism then
      # shows its own stiffness, eq. (5), to an external torque (stiffness_probe).
      hold_cables:
        q_diag: [7.2e+5, 7.2e+5, 0.0, 1.0, 1.0, 50.0]
        r_diag: [7.0e+7, 7.0e+7]
      # Identification (experiment identify): cables held stiffly and moved fast, the angle
      # and its rate left free, so that the end effector oscillates on its own (doc/identification.md).
      identify:
        q_diag: [7.2e+5, 7.2e+5, 0.0, 1.0, 1.0, 0.0]
        r_diag: [1.0e+5, 1.0e+5]
    velocity:
      max_motor_velocity: 30.0       # rad/s of the pulley shaft (alpha_dot; rho_dot = R alpha_dot)
      max_motor_acceleration: 3000.0 # rad/s^2
      # Move blocking: the cable velocity may change only at the start of each block (steps
      # of sample_time, summing to horizon_p) and is held within it: 16 increments instead
      # of 40, fine steps first. Tracks like Hu = 40 (track_1s 0.09 vs 0.08 deg), half the
      # step time (doc/mpc.md). [] = horizon_u single steps.
      move_blocks: [1, 1, 1, 1, 1, 1, 2, 2, 2, 3, 3, 4, 4, 5, 5, 4]
      # Velocity formulation presets: Q over [rho1, rho2, theta, theta_dot], R over
      # [d rho1_dot, d rho2_dot] (m/s).
      presets:
        tracking:
          q_diag: [1.0e-3, 1.0e-3, 8.0e+4, 50.0]
          r_diag: [1.0e+6, 1.0e+6]
        tracking_fast:
          q_diag: [1.0e-3, 1.0e-3, 2.1e+5, 8.0]
          r_diag: [1.0e+6, 1.0e+6]
        stiffness:
          q_diag: [7.2e+5, 7.2e+5, 8.0e+4, 1.0e-3]
          r_diag: [1.0e+6, 1.0e+6]
        hold_cables:
          q_diag: [7.2e+5, 7.2e+5, 0.0, 50.0]
          r_diag: [1.0e+6, 1.0e+6]
        identify:
          q_diag: [7.2e+5, 7.2e+5, 0.0, 0.0]
          r_diag: [3.0e+4, 3.0e+4]

/**/tension_loop:
  ros__parameters:
    kp: 8.0                    # pulley rad/s per N (motor_velocity_command: pulley shaft)
    ki: 80.0                   # pulley rad/s per N s
    feedforward: 0.0           # share of the set-point rate fed forward (0..1); see doc/mpc.md
    max_motor_velocity: 30.0   # pulley rad/s
    max_motor_acceleration: 3000.0  # rad/s^2
    antiwindup_gain: 1.0       # back-calculation gain, x ki / kp
    recovery_time: 0.1         # s: after a gap, blend from the measured tension into the
                               # set-point over this time (0 = servo at once; issue 18)
    recovery_gap_cycles: 4     # a measurement more than this many periods after the last one
                               # stepped on is a gap (the drives' watchdog: 5 periods)
    sensor_tolerance: 0.0      # N: yield only at the limits widened by this (as the MPC's)
    # N more set-points may pass the limits by (clamp): keep equal to
    # mpc_controller.recovery_margin
    recovery_margin: 0.3
    # samples of known measurement delay: gains divided as for commands that much later
    # (keep equal to mpc_controller.delay_compensation; 0 = as designed)
    measurement_delay: 0
    # yield_band_low (N, default off): wind in a cable reading this far below a lower-limit
    # set-point instead of yielding. 0.2 held the 140 ms gap at 3.53 N but trapped the rig
    # outside the feasible range in 3 of 8 combined-fault runs (doc/mpc.md): off.
