"""rps 2.1's rps.examples.state_estimation package."""
