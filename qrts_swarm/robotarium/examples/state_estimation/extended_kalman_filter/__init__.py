"""rps 2.1's rps.examples.state_estimation.extended_kalman_filter: uni_ekf (the EKF) and ekf_experiment, unchanged."""
