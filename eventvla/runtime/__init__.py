"""Runtime: schedulers (event-triggered and the baselines), blending, clocks, accounting, the
TorchScript deployment bundle and the integrator API.

Usage:
    from eventvla.runtime.schedulers import SchedulerConfig, build_scheduler
    from eventvla.runtime.loop import Runtime, run_episode
"""
