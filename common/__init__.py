"""Shared pieces of forcetrace: messages, keys, configuration, geometry and kinematics."""
