"""The policy stage: lerobot's pi05 behind one adapter (eventvla.policy.adapter), its variants, training.

Usage:
    from eventvla.policy.adapter import load_policy
    policy = load_policy("runs/x/finetune/final")
"""
