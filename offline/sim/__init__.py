"""Synthetic data: the robot's meshes, MuJoCo rendering, domain randomization, poses, datasets, vertex reduction."""
