"""What runs a policy or the expert on a robot: recording demonstrations (:mod:`~visuomotor.runtime.collect`)."""
