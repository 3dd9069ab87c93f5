"""The MuJoCo world: Panda robot, scenes, tasks, scripted experts, cameras, episode recording."""
