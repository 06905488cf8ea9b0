"""Preference learning: the reward model (its loop and Zenoh service), preference sources (scripted teacher,
terminal labeller, the in-process channel of the serial placement). See docs/reward_model.md."""
