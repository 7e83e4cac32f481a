"""The agent: its learner, policies, optimiser, advantages and configuration."""
