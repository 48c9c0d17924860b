"""The simulated world: what stands in for the object, the arm and the sensor in simulation.

Touch world (objects and ground-truth features), the kinematic Gen3, simulated feature
measurements, scenarios, trial metrics and the comparison protocol. Nothing on the robot side
(``shared`` outside this package) imports from here; simulation-only nodes do.
"""
