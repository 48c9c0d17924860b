"""The devices the services drive: the tactile camera (``camera``) and the arm (``arm``).

Each is an abstract interface with the real implementations beside it; the simulated ones
(``shared.sim.camera``, ``shared.sim.arm_sim``) live with the rest of the simulation, so nothing
here imports the simulator.
"""
