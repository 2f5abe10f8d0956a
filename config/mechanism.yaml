# Mechanism shared by every node ('/**' matches all node names): ROS 2 parameter-file format,
# so the same file feeds `--ros-args --params-file` and tensegrity_mpc.config.load_params().
#
# The paper gives none of L, k, m, R, I_m, C_v. The values below are ASSUMPTIONS, chosen so
# that the paper's own numbers come out (see ../shared/paper/NOTES.md and README "Parameters"):
# L = 0.05 m and k = 480 N/m give K_theta = 0.985 -> 0.895 N m/rad at 70 deg between
# |tau| = 8.6 N and lambda_max, as the paper reports (0.98 -> 0.89). Override any of them.
/**:
  ros__parameters:
    mechanism:
      L: 0.05          # bar length of the parallelogram (m)              ASSUMPTION
      k: 480.0         # spring stiffness (N/m)                            ASSUMPTION
      m: 0.1           # mass of one bar (kg); J = 5/3 m L^2               ASSUMPTION
      R: 0.01          # pulley radius (m); rho = R alpha                  ASSUMPTION
      I_m: 3.6e-4      # reflected motor + pulley inertia (kg m^2)         ASSUMPTION
      C_v: 1.0e-3      # motor viscous coefficient (N m s/rad)             ASSUMPTION
    limits:
      tau_min: 4.0     # cable tension limits (N), from the paper
      tau_max: 10.0
    sample_time: 0.007 # control period (s), from the paper
