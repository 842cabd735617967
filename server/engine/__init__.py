"""Pure computation: camera model, features, kinematics, detector, tracker, controller.

Nothing in this package does I/O, starts threads or reads a clock: time is an argument.
"""
