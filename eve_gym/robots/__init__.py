"""The robots: each one's kinematics, controller models and calibrated gains, apart from the steering maths.

``panda`` (forward kinematics, Jacobians, the delta controllers' gains), ``path_decoder`` (a Panda chunk as a
TCP path, per control mode), ``fetch_kinematics`` and ``fetch_decoder`` (Fetch's chain, its controller model and
the primitive mapper), ``controller_gain`` (the gains fitted on real envs). They build on the robot-free maths
of :mod:`eve_gym.ops` (rotations, ee-delta integration); the verifier input and the tasks use them.
"""
