"""voltzone.agents."""
