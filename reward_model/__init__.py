"""Preference learning: the reward-model service, preference sources (scripted teacher, terminal labeller)
and the serial in-process loop. See docs/reward_model.md."""
