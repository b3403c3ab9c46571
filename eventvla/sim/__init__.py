"""The embedded MuJoCo world (scene, perturbation protocols, stage checks), the scripted teleoperator,
and the recorder of ROS 2 MCAP / ROS 1 bag teleop logs.

Usage:
    from eventvla.sim.world import World, WorldConfig
    from eventvla.sim.teleop import ScriptedTeleop
"""
