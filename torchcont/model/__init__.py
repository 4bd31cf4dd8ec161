"""The model, pure torch: robot parameters, quaternion kinematics, the rod's discretisation and
energies, cylinder obstacles and the closed-form starts. Nothing here knows about a solver."""
