"""Reinforcement learning: population PPO, its networks and normalisers, and controller export."""
