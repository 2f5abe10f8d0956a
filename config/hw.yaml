# Hardware interface (tensegrity_hw/hw_interface.py), ROS 2 parameter-file format. Start with
#   hw_interface --ros-args --params-file config/mechanism.yaml --params-file config/hw.yaml
# (the node reads both by itself when started without --params-file). The mechanism section
# (R, k, L) and sample_time (= SYNC period) come from mechanism.yaml. SI units (m, rad, N, s)
# unless the name says otherwise. Device profile and fault table: doc/hardware.md.
/**/hw_interface:
  ros__parameters:
    emulate_devices: true     # true: emulated drives + sensor board + plant in-process on a
                              # python-can 'virtual' channel; false: the real rig
    autostart: false          # true: configure + activate at start (no lifecycle manager)
    interface: virtual        # python-can interface: socketcan on the rig
    channel: tensegrity_hw    # can0 on the rig; any name on virtual (one per graph!)
    bitrate: 1000000          # bit/s (ignored by virtual and socketcan, set with ip link)
    eds_path: ''              # '' = shipped config/tensegrity_drive.eds; else the vendor's EDS
    dbc_path: ''              # '' = shipped config/tensegrity_sensors.dbc
    master_node_id: 127       # the PC's heartbeat id (0x77F), watched by the drives (0x1016)
    master_heartbeat_ms: 20   # PC heartbeat period
    sensor_node_id: 3
    sensor_heartbeat_ms: 50   # 0x1017 of the sensor board
    boot_timeout: 2.0         # s to wait for the boot-up of every node at configure
    state_timeout: 1.0        # s for a CiA 402 transition (enable, quick stop, fault reset)
    rx_window: 0.002          # s after SYNC at most to collect TPDOs and sensor frames
    cycle_priority: 0         # SCHED_FIFO priority of the cycle thread (0 = normal)
    cable_zero: tension       # tension: rho offsets from tau and theta via eq. (2) at the
                              # first activate; fixed: use cable_offset
    cable_offset: [0.0, 0.0]  # m, rho at position actual 0 (cable_zero: fixed)
    deactivate_disable: true  # deactivate ends in SWITCH ON DISABLED (needs a brake or a
                              # non-back-drivable gear to keep tension); false: stay in
                              # QUICK STOP ACTIVE, energised and holding
    drives:
      node_ids: [1, 2]        # cable 1, cable 2
      direction: [1, 1]       # +1: positive drive velocity winds the cable in
      mode: 9                 # 9 cyclic synchronous velocity; 3 profile velocity
      fallback_mode: 3        # used when 0x6502 lacks mode 9; 0 = no fallback
      heartbeat_producer_ms: 50    # 0x1017 of the drives; lost after 3x
      heartbeat_consumer_ms: 100   # 0x1016.1: the drive faults when the PC is silent this long
      quick_stop_option: 6    # 0x605A: quick-stop ramp, stay in QUICK STOP ACTIVE (energised)
      quick_stop_decel: 500.0 # 0x6085, pulley rad/s^2
      profile_accel: 200.0    # 0x6083/0x6084 (PV mode), pulley rad/s^2
    units:                    # one place for the drive's integers; pulley radius = mechanism.R;
                              # motor_velocity_command is pulley rad/s, the gear is applied here
      increments_per_rev: 2048     # motor encoder (512 lines, quadrature)
      gear_ratio: 19.0             # motor rev per pulley rev
      velocity_unit_rpm: 1.0       # motor rpm per velocity unit (EPOS4 default; 0.001 finer)
    encoder:                  # end-effector encoder on the sensor board
      counts_per_rev: 1600         # 0.225 deg
      zero_counts: 0
      direction: 1
    load_cells:               # tau = gain * (reading - offset); 'tare' sets the offsets
      offset: [0.0, 0.0]
      gain: [1.0, 1.0]
    safety:                   # actuator side, independent of the controller
      max_velocity: 30.0      # pulley rad/s clamp (also 0x607F)
      watchdog_cycles: 5      # no command for this many cycles -> zero velocity
      tau_slack: 1.0          # N; trips once the cable has been taut
      tau_overload: 20.0      # N
      theta_min: 0.349066     # rad (20 deg)
      theta_max: 2.792527     # rad (160 deg)
      heartbeat_factor: 3.0
      stale_cycles: 5         # consecutive cycles without new data -> trip
      swing_guard: true       # scale back commands after which the end effector, the drives
                              # then stopped, would swing out of the band below (doc/faults.md)
      swing_tau_min: 3.0      # N, 2 N above tau_slack: the guard acts before the trip
      swing_tau_max: 15.0     # N, below tau_overload
      swing_angle_margin: 0.052     # rad (3 deg) beyond the feasible range of the limits
      swing_deceleration: 500.0     # pulley rad/s^2 the drives surely reach (quick_stop_decel;
                                    # PV mode: profile_accel)
      swing_hold_cycles: 2    # a command may act this many cycles (the next SYNC may be late)
    emulation:                # only with emulate_devices: true
      profile: realistic      # plant profile (config/plant.yaml)
      seed: 0
      initial_theta: 1.570796 # rad
      initial_tension: 6.0    # N, |tau| of the initial equilibrium
      brake: true             # a non-energised drive holds its position
      supports_csv: true      # false: emulated drives only offer PV (tests the fallback)
      external_torque_max: 0.1      # N m, |external_torque| clamp (stiffness_probe: 0.02)
      external_torque_timeout: 0.5  # s: a torque not re-sent this long is released (the
                                    # experiment re-sends it every sample; by hand: ros2 topic
                                    # pub -r 10 or faster); 0 = kept until the next message
