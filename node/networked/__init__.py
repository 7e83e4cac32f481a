"""The networked rules: agents that exchange values with their neighbours during the
update (the base learner, the primal-dual actor-critic, Safe Dec-PG with its tracking)."""
