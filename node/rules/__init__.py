"""The actor-update rules: the PPO family, the trust-region steps, the λ controllers, and
their registry."""
