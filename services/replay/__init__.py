"""replay: plays a recorded run's robot states (and the controller's statuses) onto the
robot interface, so the estimator can be evaluated on recorded data."""
