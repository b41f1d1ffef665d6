"""Expert policies trained on the full observation with Stable-Baselines3 / sb3-contrib."""
